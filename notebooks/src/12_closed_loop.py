# %% [markdown]
# # 12 · Closed loop: the model drives, the traffic reacts
#
# **What this notebook teaches.**
#
# 1. why the paper's planning scores (L2 to the logged path, collisions with the logged boxes) are
#    *open-loop*, and what they reward;
# 2. how `v2xwam_lite.closedloop` lets a policy drive the ego in our simulator, while every other
#    actor keeps its own rules against the ego's true state;
# 3. the controller: from a plan to one 0.5 s step of a kinematic bicycle, checked on an analytic arc;
# 4. the per-episode metrics: collision, off-road, route completion, time to clear the junction,
#    progress, jerk and lateral acceleration;
# 5. the table over 24 held-out scenes: the default with and without the roadside message, the
#    ego-only twin, constant velocity and the privileged expert, with paired differences;
# 6. a replay of the scene where the message changes the outcome most, driven again live here.
#
# **Prerequisites.** 01 (the forward pass), 05 (the planner), 09 (open-loop evaluation).
#
# > Closed-loop driving is not in the paper: real V2X-Seq-SPD logs cannot be replayed with a different
# > ego. Every number here comes from our simulator and our CPU-trained lite model, not from the paper.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import json
import math

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from v2xwam_lite import closedloop as cl
from v2xwam_lite import viz
from v2xwam_lite.notebooks import REPO, load_default_model, show_code

# %% [markdown]
# ## 1. Open loop: scoring against the log
#
# The paper (Sec. 4.1.3), like UniV2X and every cooperative planner before it, scores a plan
# $\hat{\mathbf{P}}$ against the trajectory the human driver took in the log, $\mathbf{P}^*$: the L2
# distance at 1, 2 and 3 s, and the fraction of plans whose ego box overlaps a *logged* box. The future
# is fixed: nothing the planner proposes changes what the other road users do, and the ego never
# has to live with its own plan. Two consequences:
#
# * a planner that copies the log scores zero error, whatever its plan would have caused;
# * a planner that only extrapolates the ego's current motion already scores well, because most of the
#   log is the ego continuing what it was doing. On our held-out scenes the constant-velocity planner
#   reaches about 1 m of average L2 (below).
#
# Closed-loop evaluation lets the plan act. At each 2 Hz keyframe the policy plans, the ego drives
# the first 0.5 s of that plan, the other actors react to where the ego really is, both LiDARs and
# the roadside message are simulated again from the new state, and the next plan starts from there.
# Errors accumulate, and collisions are with actors that moved because of the ego.

# %% [markdown]
# ## 2. One scene, the logged expert and the model
#
# `initial_scene(seed, index)` draws scene `index` of a synth seed exactly as `synth` would write it,
# before its first step, and the logged run of the simulator's own expert. The held-out seed is 101
# (training used seeds 0, 1 and 11). The first 1.5 s are driven by the expert, so that the model's
# first input has its H = 4 keyframes of history; from then on the policy drives.
#
# We drive the scene the table below picked for its replay: the one where dropping the message changes
# the outcome most. The model runs with the roadside message, then with the message dropped (the input
# of a vehicle frame without an infrastructure partner).

# %%
result = json.loads((REPO / "benchmarks" / "results" / "closed_loop" / "closed_loop.json").read_text())
index = result["replay"]["scene"]
scene, logged, _ = cl.initial_scene(result["seed"], index, result["duration_s"])
print(f"scene {index}: a {scene.junction.kind} junction, route {scene.variant!r}, command {scene.command}, "
      f"{len(scene.actors) - 1} other actors, {scene.duration:g} s")

torch.set_num_threads(1)  # as in the table's worker processes: the same arithmetic, so the same episodes
model, cfg = load_default_model()
with_msg = cl.ModelPolicy(model, cfg, "V2X-WAM (message)")
without = cl.ModelPolicy(model, cfg, "V2X-WAM (message dropped)", drop_message=True)
episodes = {p.name: cl.run_episode(scene, p, seed=result["seed"], logged=logged, record_frames=True)
            for p in (with_msg, without)}
for name, ep in episodes.items():
    m = ep.metrics
    print(f"{name:27s} collision {m['collision']!s:5s} route completion {100 * m['route_completion']:5.1f} %  "
          f"progress {m['progress_m']:5.1f} m  off-road {m['offroad']!s:5s} "
          f"max |jerk| {m['max_jerk']:.1f} m/s^3")

# %% [markdown]
# Closed loop is deterministic: the same scene, seed, weights and arithmetic give the same episode.
# The two episodes we just drove are the table's own episodes of this scene, metric for metric. (It is
# also sensitive: the plans feed back into the next input, so a difference in the last bits of one
# forward pass, from another thread count or another CPU, grows into centimetres of trajectory. That
# is why the table's workers and this notebook both run the model on one thread.)

# %%
stored = next(s for s in result["scenes"] if s["scene"] == index)["rows"]
for name, ep in episodes.items():
    for key in ("collision", "offroad", "route_completion", "progress_m", "max_jerk", "max_lat_acc"):
        a, b = ep.metrics[key], stored[name][key]
        assert (a == b) if isinstance(a, bool) else math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-4), (name, key, a, b)
print("both live episodes reproduce the stored table's rows")

# %% [markdown]
# ## 3. From a plan to a control: the kinematic bicycle
#
# The policy returns ten waypoints, 0.5 s apart, in the current ego frame (x forward, y left). The ego
# follows only the first: the arc of constant curvature from its pose (heading +x) through
# $(x, y)$ has
#
# $$\kappa = \frac{2y}{x^2 + y^2}, \qquad L = \frac{\theta}{\kappa}, \quad \theta = 2\,\mathrm{atan2}(y, x),$$
#
# and the constant acceleration that covers $L$ in $\Delta t$ = 0.5 s from speed $v_0$ is
# $a = 2 (L - v_0 \Delta t) / \Delta t^2$. Both are clipped to the car's limits: braking to
# -7 m/s², the ego driver's own IDM acceleration, and a 30° steering lock at a 2.7 m wheelbase
# ($|\kappa| \le \tan 30° / 2.7$ = 0.214 1/m). `advance` integrates the motion exactly.

# %%
print(show_code(cl.track_waypoint))

# %% [markdown]
# An analytic check: a waypoint on a circle of radius $R$ = 20 m, a quarter of a radian of arc ahead,
# reached at the speed the ego already has, asks for curvature $1/R$ and no acceleration; driving that
# control for 0.5 s with `advance` lands exactly on the waypoint.

# %%
R, theta, v0 = 20.0, 0.25, 10.0
waypoint = (R * math.sin(theta), R * (1 - math.cos(theta)))   # arc length R * theta = 5 m = v0 * 0.5 s
limits = cl.KinematicLimits.for_ego(scene.actors[0])
a, kappa = cl.track_waypoint(waypoint, v0, limits)
x, y, yaw, v = cl.advance(0.0, 0.0, 0.0, v0, a, kappa, 0.5)
print(f"curvature {kappa:.5f} 1/m (1/R = {1 / R:.5f}), acceleration {a:.2e} m/s^2")
print(f"after 0.5 s: ({x:.4f}, {y:.4f}) m, heading {yaw:.4f} rad; the waypoint ({waypoint[0]:.4f}, {waypoint[1]:.4f})")
assert math.isclose(kappa, 1 / R, rel_tol=1e-9) and abs(a) < 1e-9
assert math.hypot(x - waypoint[0], y - waypoint[1]) < 1e-9 and math.isclose(yaw, theta, rel_tol=1e-9)

# %% [markdown]
# ## 4. What one episode measures
#
# `episode_metrics` scores the policy's part of the episode (from 1.5 s to the end, or to the first
# collision, where the episode stops):
#
# * **collision**: the ego box overlaps the oriented box of any live actor at a 0.1 s step;
# * **off-road**: a corner of the ego box leaves the road surface (lanes, shoulders, junction);
# * **route completion**: the fraction of the commanded route covered, until the ego first leaves its
#   route by more than 2.5 m (a wrong turn ends the route);
# * **time to clear**: when the ego's rear leaves the junction along its route;
# * **progress**: metres along the route; **max |jerk|** and **max |lateral acceleration|**: comfort.
#
# The table aggregates each metric over the 24 episodes with a seeded 95 % percentile bootstrap
# interval, and gives paired per-scene differences between the model with and without the message:
# the same scenes were driven by both, so each scene gives one difference.

# %% [markdown]
# ## 5. The table: 24 held-out scenes
#
# It was made by one command (about 9 minutes on 2 cores), and is stored in
# `benchmarks/results/closed_loop/`:
#
#     python -m v2xwam_lite drive --workers 2 --out benchmarks/results/closed_loop
#
# Each row drives the same 24 scenes (seed 101, 20 s each, every 8 consecutive scenes covering the
# junction kinds and commands). The last column is the open-loop L2 of the same policy on the same
# scenes' logged expert runs, so the two kinds of score sit side by side.

# %%
table, diffs = result["table"], result["differences"]
names = list(table)
cols = [("collision", "collision %"), ("offroad", "off-road %"), ("route_completion", "route %"),
        ("progress_m", "progress m"), ("max_jerk", "jerk m/s3"), ("open_loop_l2", "open-loop L2 m")]
print(f"{'policy':27s}" + "".join(f"{label:>22s}" for _, label in cols))
for name in names:
    print(f"{name:27s}" + "".join(f"{table[name][k]['mean']:7.2f} [{table[name][k]['lo']:6.2f},{table[name][k]['hi']:6.2f}]"
                                   for k, _ in cols))
assert all(table[n]["collision"]["n"] == result["episodes"] == 24 for n in names)

# %% [markdown]
# The paired differences, the model with the message minus each other model row, per scene:

# %%
for pair, row in diffs.items():
    print(pair)
    for k, label in cols[:4]:
        d = row[k]
        print(f"   {label:16s} {d['mean']:+7.2f}  95 % interval [{d['lo']:+.2f}, {d['hi']:+.2f}]  ({d['n']} scenes)")

# %% [markdown]
# What the table says, computed from it (these sentences follow the numbers when the table is made
# again with other weights):

# %%
def verdict(d: dict, better: str) -> str:
    """'better' / 'worse' / 'no difference beyond the interval' for a paired difference."""
    lo, hi = d["lo"], d["hi"]
    if better == "lower":
        lo, hi = -hi, -lo
    return "better" if lo > 0 else "worse" if hi < 0 else "no difference beyond the interval"


key = "V2X-WAM (message) - V2X-WAM (message dropped)"
msg = diffs[key]
coll, route = verdict(msg["collision"], "lower"), verdict(msg["route_completion"], "higher")
print(f"With the message, against the same model with it dropped: collisions {coll} "
      f"({msg['collision']['mean']:+.1f} points), route completion {route} ({msg['route_completion']['mean']:+.1f} points).")
target = coll == "better" and route != "worse"
print("Fewer collisions with at least as many routes, beyond the interval:", "yes" if target else "no")
m, cv = table["V2X-WAM (message)"], table["constant velocity"]
completed = {n: sum(s["rows"][n]["route_completion"] >= 1.0 for s in result["scenes"]) for n in names}
print(f"Route completion is the mean fraction of the route covered: {m['route_completion']['mean']:.0f} % for the "
      f"model with the message, {cv['route_completion']['mean']:.0f} % for constant velocity. Routes driven to "
      f"the end: {completed['V2X-WAM (message)']} of {result['episodes']} against "
      f"{completed['constant velocity']} of {result['episodes']}.")
by_open = sorted(names, key=lambda n: table[n]["open_loop_l2"]["mean"])
by_closed = sorted(names, key=lambda n: (table[n]["collision"]["mean"], -table[n]["route_completion"]["mean"]))
print("ranked by open-loop L2:          ", " < ".join(by_open))
print("ranked by closed-loop collisions:", " < ".join(by_closed))
agree = by_open == by_closed
print("The two rankings", "agree." if agree else "disagree.")

# %% [markdown]
# Those rankings order the rows' means. Whether the model really drives worse than constant velocity
# is a paired question too: the same 24 scenes, one difference per scene (`closedloop.differences`,
# with the table's bootstrap), and a verdict only where the interval excludes zero.

# %%
vs_cv = cl.differences(result["scenes"], [("V2X-WAM (message)", "constant velocity")])[
    "V2X-WAM (message) - constant velocity"]
lower_better = {"collision": "lower", "offroad": "lower", "route_completion": "higher", "progress_m": "higher",
                "open_loop_l2": "lower"}
cv_verdicts = {k: verdict(vs_cv[k], b) for k, b in lower_better.items()}
for k, label in (("collision", "collisions (points)"), ("offroad", "off-road (points)"),
                 ("route_completion", "route completion (points)"), ("progress_m", "progress (m)"),
                 ("open_loop_l2", "open-loop L2 (m)")):
    d = vs_cv[k]
    v = cv_verdicts[k]
    print(f"model - constant velocity, {label:26s} {d['mean']:+7.2f}  [{d['lo']:+7.2f}, {d['hi']:+7.2f}]  -> "
          + (v if v.startswith("no difference") else f"the model is {v}"))

# %% [markdown]
# ## 6. The replay
#
# The scene where the message changed the outcome most, driven above with and without it. Each panel
# is the ego frame (forward up, metres): the drivable area (grey), the model's predicted occupancy over
# the next 3 s (purple, its colour bar on the right), the actors coloured by who sees them (filled red:
# only the roadside unit), the path driven so far and the plan being followed. The first row is the
# keyframe at which the two drives part, the second the end of the shorter episode: an episode that
# ends in a collision between keyframes is shown at its last keyframe before it, with the collision
# named in the title (`viz.replay_frames_at`). The animated version is
# `benchmarks/results/closed_loop/closed_loop_replay.gif`.

# %%
panels = [ep.frames for ep in episodes.values()]
a, b = (ep.world for ep in episodes.values())
n = min(a.filled, b.filled)
apart = np.hypot(a.x[0, :n] - b.x[0, :n], a.y[0, :n] - b.y[0, :n]) > 1.0  # ego centres more than 1 m apart
assert apart.any(), "the two drives of the replay scene part"
t_part = cl.SIM_START + int(np.argmax(apart)) * cl.FRAME_DT
k_part = max(k for k, f in enumerate(panels[0]) if f["t"] <= t_part + 1e-9 and f["plan"] is not None)
k_end = min(len(frames) for frames in panels) - 1
rows = {"part": viz.replay_frames_at(panels, k_part), "end": viz.replay_frames_at(panels, k_end)}
for shown in rows.values():
    fig = viz.closed_loop_frame_figure(shown, cfg.grid)
    display(fig)
    plt.close(fig)
roadside_only = [int((np.asarray(f["seen"]) == "roadside").sum()) for f in panels[0]]
print(f"actors seen only by the roadside unit, per keyframe of the message episode: {roadside_only}")
f = rows["part"][0]
rsu = f["boxes"][f["seen"] == "roadside", :2]
near = np.linalg.norm(f["plan"][:, None] - rsu[None], axis=-1).min() if len(rsu) else float("nan")
gap = float(np.hypot(*(rows["part"][0]["plan"][-1] - rows["part"][1]["plan"][-1])))
print(f"what to see (first row, t = {f['t']:.1f} s): the ego centres part by more than 1 m at t = {t_part:.1f} s, "
      f"{t_part - f['t']:.1f} s after this keyframe; the two plans' last waypoints (each in its ego's frame) lie "
      f"{gap:.1f} m apart; {len(rsu)} roadside-only actors are on the map, the nearest {near:.1f} m from the "
      "message episode's plan")
ends = "; ".join(f"{fr['name']} at t = {fr['t']:.1f} s" + (f", {fr['event']}" if fr.get("event") else "")
                 for fr in rows["end"])
print(f"what to see (second row): {ends}")
assert all(fr["drivable"] is not None and fr["occ"] is not None for shown in rows.values() for fr in shown)

# %% [markdown]
# What to see: where the two episodes part, and whether a red (roadside-only) actor is near the plan
# when they do. The frames are drawn from the episodes' own records, so the figure and the printed
# metrics above describe the same two drives. In this scene the message changes the outcome, but not
# into a good drive: with it the ego avoids the collision and leaves the road instead.

# %%
assert episodes["V2X-WAM (message dropped)"].metrics["collision"] != episodes["V2X-WAM (message)"].metrics["collision"]
assert not episodes["V2X-WAM (message)"].metrics["collision"] and episodes["V2X-WAM (message)"].metrics["offroad"]
print("with the message:", "collision" if episodes["V2X-WAM (message)"].metrics["collision"] else "no collision",
      "| off-road:", episodes["V2X-WAM (message)"].metrics["offroad"])

# %% [markdown]
# ## What the table says about our model
#
# Written from the paired intervals above (the sentences follow the numbers when the table is made
# again). Imitating the log one step ahead is not driving: small errors take the ego into states the
# log never showed, and a model trained open-loop on logged samples has not learned to recover from
# them.

# %%
ratio = m["open_loop_l2"]["mean"] / cv["open_loop_l2"]["mean"]
closed = {"collision": "collisions", "offroad": "off-road", "route_completion": "route completion",
          "progress_m": "progress"}
worse, better, even = ([name for k, name in closed.items() if cv_verdicts[k] == v]
                       for v in ("worse", "better", "no difference beyond the interval"))
print(f"Open loop, the model's L2 to the logged future is {ratio:.2f} x constant velocity's "
      f"({cv_verdicts['open_loop_l2']} beyond the paired interval).")
print(f"Closed loop, against constant velocity on the same {result['episodes']} scenes, the model is worse on "
      f"{', '.join(worse) or 'nothing'}, better on {', '.join(better) or 'nothing'}, and within the interval on "
      f"{', '.join(even) or 'nothing'}.")
print(f"The roadside message, against the same model with it dropped: collisions {coll}, route completion {route}.")
assert cv_verdicts["open_loop_l2"] == "better" and cv_verdicts["offroad"] == "worse"
assert cv_verdicts["route_completion"] == "worse" and cv_verdicts["collision"] == "no difference beyond the interval"
assert coll == route == "no difference beyond the interval"

# %% [markdown]
# ## Takeaways
#
# * Open-loop scores compare a plan with the log; the future does not react to the plan, so copying or
#   extrapolating the log scores well.
# * Closed loop lets the plan act: the ego drives the first 0.5 s of every plan, the traffic reacts to the
#   ego's true state, and the sensors and the message are simulated again from there.
# * The model's input in closed loop is built by the same sample builder as in training, from the same
#   file layout: the batch contract does not change.
# * Whether the roadside message helps when the ego must live with its plans is measured here, with a
#   paired interval over the same scenes, and the sentences above say what came out.
# * On our benchmark the trained model, far better than constant velocity open loop, leaves the road more
#   often and covers less of its route closed loop, beyond the paired interval; its collisions are within
#   the interval (the assert of the section above). An open-loop score alone would have hidden that.
#
# ## What we checked
#
# * Both live episodes reproduce the stored table's rows for their scene.
# * The controller hits a waypoint on a circle of radius 20 m exactly, with curvature 1/R and no
#   acceleration.
# * The unit tests (`tests/test_closedloop.py`) check that replaying the logged expert's actions
#   reproduces the logged scene, and that a policy driving into a parked car collides at the step the
#   geometry gives.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/12_closed_loop.md`](solutions/12_closed_loop.md).
#
# 1. Drive the same scene with `cl.ConstantVelocityPolicy(cfg)` and with `cl.ExpertPolicy()`. How do
#    their metrics compare with the model's?
# 2. Make the ego's steering lock 15° (`cl.KinematicLimits(kappa_max=...)`) in `track_waypoint`. Which
#    waypoint of the analytic check can it still reach in one step?
# 3. In `result["scenes"]`, find the scene where the ego-only twin's route completion differs most from
#    the model's with the message, and drive both there (`cl.ModelPolicy.from_checkpoint(
#    checkpoint_path("lite_default_ego_only.pt"), "twin")`). Does a roadside-only actor explain it?
# 4. Why does the episode stop at the first collision instead of driving on?
