"""JupyterLab in a real browser: two interactive notebooks run and their sliders redraw the figure.

The test starts ``jupyter lab`` with this interpreter on 127.0.0.1 (a free port, a random token
that every request and the browser's first URL carry, so no other local user can run code through
it; ``allow_root`` only where the test runs as root) with temporary root, config, data, runtime,
settings and workspace folders. The notebooks under test
are copied into that root, so the stored notebooks are never saved over. Headless Chromium (found
on PATH as ``chromium``, or the executable named by ``V2XWAM_CHROMIUM``), driven by Playwright,
opens each notebook, clears the stored outputs, runs all cells from the Run menu, checks that
every code cell ran and none shows an error, moves one slider of the widget with the keyboard
(Home: its minimum) and checks that the figure under the widget changed.

Screenshots (figure and whole widget before and after, the widget's cell after) and the browser
console go to ``tests/output/browser/`` (git-ignored); a failing notebook also leaves a full-page
screenshot there. The test is skipped, with the reason, when Playwright, JupyterLab or Chromium
is missing.
"""
import contextlib
import io
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "output" / "browser"
# notebook -> label of the slider the test moves (the communication and the action-conditioning notebook)
CASES = {"03_communication.ipynb": "bits b", "06_world_model.ipynb": "speed scale"}
SERVER_START_S = 90.0  # a cold JupyterLab start on a busy 2-core machine takes 5-20 s
RUN_ALL_S = 180.0      # each notebook runs in 5-20 s on a 2-core CPU; generous for shared machines
REDRAW_S = 90.0        # one widget callback (a world-model forward for notebook 06) is about a second
# JupyterLab settings: no news / update prompts and no toasts over the screenshots.
LAB_SETTINGS = {"@jupyterlab/apputils-extension/notification.jupyterlab-settings":
                {"fetchNews": "false", "checkForUpdates": False, "doNotDisturbMode": True}}


# --------------------------------------------------------------------------- what the test needs
def _chromium_path() -> str:
    """The Chromium executable: ``V2XWAM_CHROMIUM`` or ``chromium`` / ``chromium-browser`` on PATH."""
    override = os.environ.get("V2XWAM_CHROMIUM")
    if override:
        if not (Path(override).is_file() and os.access(override, os.X_OK)):
            pytest.skip(f"V2XWAM_CHROMIUM={override} is not an executable file")
        return override
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    pytest.skip("Chromium not found (no chromium or chromium-browser on PATH): install Debian's "
                "chromium package (apt-get install chromium) or set V2XWAM_CHROMIUM to a Chromium executable")


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium through Playwright's sync API (the system browser: no Playwright download)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="the Python package playwright is not "
                                   "installed (pip install -r environment.txt)")
    pytest.importorskip("jupyterlab", reason="the Python package jupyterlab is not installed")
    path = _chromium_path()
    with sync_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=path, headless=True)
        try:
            yield chromium
        finally:
            chromium.close()


# --------------------------------------------------------------------------- the JupyterLab server
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lab_env(home: Path) -> dict:
    """This process's environment with every Jupyter folder (but the installed extensions) in ``home``."""
    env = dict(os.environ)
    env.pop("JUPYTER_PATH", None)  # a user path could hold a competing "python3" kernelspec
    for var, sub in [("JUPYTER_CONFIG_DIR", "config"), ("JUPYTER_DATA_DIR", "data"),
                     ("JUPYTER_RUNTIME_DIR", "runtime"), ("JUPYTERLAB_SETTINGS_DIR", "settings"),
                     ("JUPYTERLAB_WORKSPACES_DIR", "workspaces")]:
        env[var] = str(home / sub)
        (home / sub).mkdir(parents=True, exist_ok=True)
    for name, values in LAB_SETTINGS.items():
        path = home / "settings" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(values))
    return env


def _start_lab(root: Path, home: Path, port: int) -> tuple[subprocess.Popen, str]:
    """Start JupyterLab with a fresh random token; returns (process, token)."""
    token = secrets.token_hex(32)
    cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", "--ServerApp.ip=127.0.0.1",
           f"--ServerApp.port={port}", "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}",
           "--ServerApp.password=", f"--ServerApp.root_dir={root}"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:  # JupyterLab refuses to run as root without it
        cmd.append("--ServerApp.allow_root=True")
    log = open(home / "server.log", "ab")
    try:
        return subprocess.Popen(cmd, env=_lab_env(home), stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True), token
    finally:
        log.close()


def _get(url: str, token: str, timeout: float):
    """GET ``url`` with the server's token (the Authorization header JupyterLab accepts)."""
    return urllib.request.urlopen(urllib.request.Request(url, headers={"Authorization": f"token {token}"}),
                                  timeout=timeout)


def _log_tail(home: Path, n: int = 3000) -> str:
    return (home / "server.log").read_text(errors="replace")[-n:]


def _wait_for_server(proc: subprocess.Popen, url: str, token: str, home: Path) -> bool:
    """Poll ``api/status`` until it answers (True) or the server exits (False).

    Raises TimeoutError after SERVER_START_S.
    """
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            with _get(url + "api/status", token, timeout=5) as r:
                if r.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.3)
    raise TimeoutError(f"jupyter lab did not answer at {url} "
                       f"within {SERVER_START_S:.0f} s:\n{_log_tail(home)}")


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM (JupyterLab then shuts its kernels down), SIGKILL after 20 s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture(scope="module")
def lab(browser, tmp_path_factory):
    """A running JupyterLab serving copies of the notebooks under test: dict url, token, home, proc."""
    home = tmp_path_factory.mktemp("jupyter")
    root = home / "root"
    root.mkdir()
    for name in CASES:
        shutil.copy2(ROOT / "notebooks" / name, root / name)
    for attempt in range(3):  # the free port can be taken between choosing and binding it
        port = _free_port()
        url = f"http://127.0.0.1:{port}/"
        proc, token = _start_lab(root, home, port)
        try:
            if _wait_for_server(proc, url, token, home):
                yield {"url": url, "token": token, "home": home, "proc": proc}
                return
        finally:
            _stop(proc)
    raise RuntimeError(f"jupyter lab exited before answering (3 tries):\n{_log_tail(home)}")


def _api(lab: dict, path: str):
    with _get(lab["url"] + path, lab["token"], timeout=10) as r:
        return json.load(r)


def _kernel_prefix(lab: dict, notebook: str) -> str:
    """``sys.prefix`` of the kernel JupyterLab started for ``notebook`` (asked over its connection file)."""
    from jupyter_client import BlockingKernelClient

    session = next(s for s in _api(lab, "api/sessions") if s["path"] == notebook)
    connection = lab["home"] / "runtime" / f"kernel-{session['kernel']['id']}.json"
    client = BlockingKernelClient(connection_file=str(connection))
    client.load_connection_file()
    client.start_channels()
    try:
        out = []
        client.execute_interactive("import sys; print(sys.prefix, end='')", timeout=30,
                                   output_hook=lambda m: out.append(m["content"].get("text", "")))
        return "".join(out)
    finally:
        client.stop_channels()


# --------------------------------------------------------------------------- the page
# The status bar reads "Python 3 (ipykernel) | Idle" once a kernel is connected and idle
# (the toolbar indicator already says idle while the kernel is still initializing).
KERNEL_IDLE = "/\\|\\s*Idle/.test(document.querySelector('#jp-main-statusbar')?.textContent ?? '')"
RUN_FINISHED = f"""() => {{
  const prompts = [...document.querySelectorAll('.jp-Notebook .jp-CodeCell .jp-InputPrompt')]
    .map(e => e.textContent.trim());
  return prompts.length > 0 && /\\d/.test(prompts[0]) && !prompts.some(t => t.includes('*')) && {KERNEL_IDLE};
}}"""
ERROR_TEXT = re.compile(r"Traceback|\b\w+(Error|Exception)\b")


def _menu(page, top: str, item: str) -> None:
    page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(f"^{top}$")).click()
    # by Lumino's label class: JupyterLab's accessible names for menu items change between versions
    page.locator(".lm-Menu .lm-Menu-itemLabel", has_text=re.compile(f"^{re.escape(item)}$")).click()


def _wait_for_kernel(page) -> None:
    """Wait until the notebook's kernel is idle, accepting the preselected kernel if JupyterLab asks.

    JupyterLab sometimes shows "Select Kernel" although the notebook's kernel exists (when it opens
    the notebook before the kernel list has loaded); a person clicks Select there, and so do we.
    """
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        dialog = page.locator(".jp-Dialog", has_text="Select Kernel")
        if dialog.count():
            dialog.locator(".jp-mod-accept").click()
        elif page.evaluate(KERNEL_IDLE):
            return
        time.sleep(0.3)
    raise TimeoutError(f"the notebook's kernel was not idle within {SERVER_START_S:.0f} s")


def _open_and_run_all(page, lab: dict, notebook: str) -> None:
    """Open the notebook (the token in the URL logs the page in), clear its outputs, run all cells."""
    page.goto(f"{lab['url']}lab/tree/{notebook}?reset&token={lab['token']}", wait_until="domcontentloaded")
    page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=SERVER_START_S * 1000)
    _wait_for_kernel(page)
    _menu(page, "Edit", "Clear Outputs of All Cells")
    assert page.locator(".jp-Notebook .jp-OutputArea-output").count() == 0, "stored outputs were not cleared"
    _menu(page, "Run", "Run All Cells")
    page.wait_for_function(RUN_FINISHED, timeout=RUN_ALL_S * 1000, polling=500)


def _texts(page, selector: str) -> list[str]:
    """textContent of every match (innerText is empty for cells JupyterLab has not painted off screen)."""
    return page.locator(selector).evaluate_all("es => es.map(e => e.textContent)")


def _cell_errors(page) -> list[str]:
    """Texts of the error outputs and widget-rendering failures in the notebook."""
    stderr = _texts(page, '.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]')
    outputs = _texts(page, ".jp-OutputArea-output")
    return ([t for t in stderr if ERROR_TEXT.search(t)]
            + [t for t in outputs if re.search("Error displaying widget|Error rendering", t)])


def _unexecuted_cells(page) -> list[int]:
    prompts = _texts(page, ".jp-Notebook .jp-CodeCell .jp-InputPrompt")
    return [i for i, t in enumerate(prompts) if not re.fullmatch(r"\[\d+\]:", t.strip())]


def _widget(page, label: str):
    """(box, slider handle, figure image) of the ipywidgets box holding the slider named ``label``."""
    slider = page.locator(".widget-slider", has=page.locator(f'.widget-label:text-is("{label}")'))
    assert slider.count() == 1, f"expected one rendered slider {label!r}, found {slider.count()}"
    box = page.locator(".widget-vbox", has=slider)
    assert box.count() == 1, f"expected one widget box around {label!r}, found {box.count()}"
    figure = box.locator(".widget-output .jp-OutputArea-output[data-mime-type='image/png'] img")
    assert figure.count() == 1, f"the widget with {label!r} shows {figure.count()} figures, expected 1"
    return box, slider.locator(".noUi-handle"), figure


def _wait_new_figure(figure, old_src: str) -> None:
    """Wait until the widget's Output holds a different, fully decoded PNG (the img element is replaced)."""
    deadline = time.monotonic() + REDRAW_S
    while time.monotonic() < deadline:
        if figure.count() == 1 and figure.get_attribute("src") != old_src:
            figure.evaluate("img => img.decode()")
            return
        time.sleep(0.2)
    raise AssertionError(f"the figure under the widget did not change within {REDRAW_S:.0f} s")


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image  # a matplotlib dependency

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)  # (H, W, 3)


def _changed_fraction(before: bytes, after: bytes) -> float:
    """Fraction of pixels whose colour moved by more than 16 levels in some channel (1.0 if sizes differ)."""
    a, b = _pixels(before), _pixels(after)
    if a.shape != b.shape:
        return 1.0
    return float((np.abs(a - b).max(axis=-1) > 16).mean())


def _move_slider(page, label: str, stem: str) -> dict:
    """Screenshot, press Home on the slider, wait for the redraw, screenshot again; returns what changed."""
    box, handle, figure = _widget(page, label)
    figure.scroll_into_view_if_needed()
    figure.evaluate("img => img.decode()")
    src, readout = figure.get_attribute("src"), box.locator(".widget-html-content").text_content()
    before = figure.screenshot(path=str(OUT / f"{stem}_figure_before.png"))
    box.screenshot(path=str(OUT / f"{stem}_widget_before.png"))
    value = handle.get_attribute("aria-valuenow")
    handle.focus()
    handle.press("Home")
    _wait_new_figure(figure, src)
    after = figure.screenshot(path=str(OUT / f"{stem}_figure_after.png"))
    box.screenshot(path=str(OUT / f"{stem}_widget_after.png"))
    page.locator(".jp-CodeCell", has=box).screenshot(path=str(OUT / f"{stem}_cell_after.png"))
    return {"value": (value, handle.get_attribute("aria-valuenow"), handle.get_attribute("aria-valuemin")),
            "readout": (readout, box.locator(".widget-html-content").text_content()),
            "changed": _changed_fraction(before, after)}


# --------------------------------------------------------------------------- the tests
def test_lab_server_is_started_with_a_fresh_random_token(tmp_path, monkeypatch):
    started = []

    class Recorder:
        def __init__(self, cmd, **kwargs):
            started.append(cmd)

    monkeypatch.setattr(subprocess, "Popen", Recorder)
    (_, first), (_, second) = _start_lab(tmp_path, tmp_path, 8888), _start_lab(tmp_path, tmp_path, 8888)
    option = "--IdentityProvider.token="
    tokens = [next(a.removeprefix(option) for a in cmd if a.startswith(option)) for cmd in started]
    assert tokens == [first, second] and first != second
    assert all(re.fullmatch(r"[0-9a-f]{64}", t) for t in tokens)              # 256 random bits each
    assert ("--ServerApp.allow_root=True" in started[0]) == (os.geteuid() == 0)


@pytest.mark.slow
def test_lab_server_refuses_requests_without_the_token(lab):
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(lab["url"] + "api/sessions", timeout=10)
    assert err.value.code == 403
    assert isinstance(_api(lab, "api/sessions"), list)


@pytest.mark.slow  # starts JupyterLab and Chromium and runs notebooks in them
@pytest.mark.parametrize("notebook", list(CASES))
def test_notebook_slider_redraws_the_figure_in_jupyterlab(lab, browser, notebook):
    specs = _api(lab, "api/kernelspecs")["kernelspecs"]
    assert "python3" in specs, f"JupyterLab offers no python3 kernel (the notebooks' kernel): {sorted(specs)}"
    OUT.mkdir(parents=True, exist_ok=True)
    stem = Path(notebook).stem
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    console = []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
    try:
        _open_and_run_all(page, lab, notebook)
        errors = _cell_errors(page)
        assert not errors, f"{notebook} shows errors:\n" + "\n".join(errors)
        assert not _unexecuted_cells(page), f"{notebook}: code cells {_unexecuted_cells(page)} did not run"
        moved = _move_slider(page, CASES[notebook], stem)
        errors = _cell_errors(page)
        assert not errors, f"{notebook} shows errors after the slider moved:\n" + "\n".join(errors)
    except BaseException:
        with contextlib.suppress(Exception):  # keep the original failure if the page is gone
            page.screenshot(path=str(OUT / f"{stem}_failure.png"), full_page=True)
        raise
    finally:
        (OUT / f"{stem}_console.log").write_text("\n".join(console) + "\n")
        context.close()
    (old, new, lowest), (text_before, text_after) = moved["value"], moved["readout"]
    assert new == lowest != old, (f"slider {CASES[notebook]!r}: value {old} -> {new}, "
                                  f"expected its minimum {lowest}")
    assert text_after != text_before, f"the readout did not change: {text_before!r}"
    assert moved["changed"] > 0.005, f"only {moved['changed']:.2%} of the figure's pixels changed"
    assert _kernel_prefix(lab, notebook) == sys.prefix, (
        "JupyterLab ran the notebook in another environment's kernel")


@pytest.mark.slow
def test_a_failing_cell_is_reported_and_stops_the_run(lab, browser):
    import nbformat

    book = nbformat.v4.new_notebook(metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                             "language": "python"}})
    book.cells = [nbformat.v4.new_code_cell("import sys\nprint('a warning', file=sys.stderr)"),
                  nbformat.v4.new_code_cell("1 / 0"), nbformat.v4.new_code_cell("print('after')")]
    nbformat.write(book, lab["home"] / "root" / "failing.ipynb")
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        page = context.new_page()
        _open_and_run_all(page, lab, "failing.ipynb")
        errors, unexecuted = _cell_errors(page), _unexecuted_cells(page)
    finally:
        context.close()
    assert len(errors) == 1 and "ZeroDivisionError" in errors[0]  # the stderr warning is not an error
    assert unexecuted == [2]
