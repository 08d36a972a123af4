"""The studies: measurements made with a trained model, each writing its own report.

- :mod:`~v2xwam_lite.studies.ablate`: the Table 4 ablations (paper Sec. 4.4), each variant retrained
  from scratch under one recipe and scored with paired bootstrap intervals.
- :mod:`~v2xwam_lite.studies.faults`: the cooperative fault suite: the roadside message dropped,
  delayed, misplaced, corrupted or thinned, and what each costs.
- :mod:`~v2xwam_lite.studies.diagnostics`: what limits a trained model: planning beside the
  constant-velocity planner, perception per actor and by distance, counterfactual plans.

The old module paths ``v2xwam_lite.ablate``, ``v2xwam_lite.faults`` and ``v2xwam_lite.diagnostics``
name the same module objects.
"""
