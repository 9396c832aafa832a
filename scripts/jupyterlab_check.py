"""The notebooks as a reader meets them: JupyterLab in headless Chromium, on loopback.

    .venv/bin/python scripts/jupyterlab_check.py --out scratch/browser

Three checks, each with a screenshot in ``--out``:

1. **open and close leaves the tree clean**: every source notebook (``notebooks/*.ipynb``) is
   opened with its kernel started, left open past JupyterLab's autosave (set to a few seconds
   here), and closed; its file on disk must be byte-identical afterwards, and JupyterLab must
   not have marked it modified;
2. **results without running anything**: the executed notebooks (``notebooks/executed/``) show
   their figures and tables, no cell executed; a screenshot of notebook 03's Figure 3 and
   Table 3;
3. **the watch widget**: a copy of notebook 04 (in a temporary folder under ``scratch/``, so that
   the source stays clean) runs its first cells and the widget's, types a layout, presses
   *Watch* and waits for the video.

Chromium is Debian's package (``apt-get install chromium``); it is driven over the DevTools
protocol with ``websocket-client`` (a JupyterLab dependency), so nothing else is installed.
Exit status 0 when every check passes; a JSON report is printed and written to ``--out``.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Autosave interval of the JupyterLab under test, in seconds (its default is 120): a notebook
# left open twice this long would have been saved if JupyterLab considered it modified.
AUTOSAVE_S = 3


def chromium() -> str | None:
    """The Chromium binary (Debian's ``chromium``), or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, timeout: float) -> bytes:
    end = time.time() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                return r.read()
        except OSError:
            if time.time() > end:
                raise TimeoutError(f"nothing answered at {url} in {timeout:.0f} s") from None
            time.sleep(0.5)


class Lab:
    """A JupyterLab server on loopback with its own config, settings and workspaces (so that
    the user's and this machine's stay untouched), serving the repository."""

    def __init__(self, tmp: Path):
        self.port, self.token = _free_port(), secrets.token_hex(16)
        settings = tmp / "settings" / "@jupyterlab" / "docmanager-extension"
        settings.mkdir(parents=True)
        (settings / "plugin.jupyterlab-settings").write_text(
            json.dumps({"autosave": True, "autosaveInterval": AUTOSAVE_S}))
        env = dict(os.environ, JUPYTER_CONFIG_DIR=str(tmp / "config"),
                   JUPYTERLAB_SETTINGS_DIR=str(tmp / "settings"),
                   JUPYTERLAB_WORKSPACES_DIR=str(tmp / "workspaces"),
                   JUPYTER_RUNTIME_DIR=str(tmp / "runtime"),
                   MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        jupyter = Path(sys.executable).with_name("jupyter")
        self.proc = subprocess.Popen(
            [str(jupyter), "lab", "--no-browser", f"--port={self.port}",
             "--ServerApp.ip=127.0.0.1", f"--IdentityProvider.token={self.token}",
             "--LabApp.expose_app_in_browser=True", f"--ServerApp.root_dir={ROOT}",
             *(["--allow-root"] if os.geteuid() == 0 else [])],
            env=env, stdout=open(tmp / "lab.log", "wb"), stderr=subprocess.STDOUT)
        try:
            _wait_http(f"http://127.0.0.1:{self.port}/api/status?token={self.token}", 90)
        except TimeoutError:
            self.close()
            raise RuntimeError("JupyterLab did not start:\n"
                               + (tmp / "lab.log").read_text()[-2000:]) from None

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}/lab/tree/{path}?token={self.token}&reset"

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


class Browser:
    """Headless Chromium, one page, driven over the DevTools protocol."""

    def __init__(self, tmp: Path, width: int = 1400, height: int = 1600):
        import websocket

        port = _free_port()
        self.proc = subprocess.Popen(
            [chromium(), "--headless=new", f"--remote-debugging-port={port}",
             f"--user-data-dir={tmp / 'chromium'}", f"--window-size={width},{height}",
             "--no-sandbox", "--no-first-run", "--disable-gpu", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        pages = json.loads(_wait_http(f"http://127.0.0.1:{port}/json", 60))
        page = next(p for p in pages if p["type"] == "page")
        self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120,
                                              suppress_origin=True)
        self.next_id = 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def js(self, expr: str):
        """The value of a JavaScript expression (promises awaited)."""
        r = self.call("Runtime.evaluate", expression=expr, awaitPromise=True,
                      returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr[:80]}...: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expr: str, timeout: float, what: str):
        end = time.time() + timeout
        while time.time() < end:
            try:
                if self.js(expr):
                    return
            except RuntimeError:
                pass
            time.sleep(0.5)
        raise TimeoutError(f"{what}: not after {timeout:.0f} s")

    def open(self, url: str):
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        self.wait("!!(window.jupyterapp && document.querySelector('.jp-Notebook .jp-Cell'))",
                  120, f"a notebook at {url}")

    def screenshot(self, path: Path):
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self):
        try:
            self.ws.close()
        finally:
            self.proc.terminate()


# The open notebook panel (headless, nothing has focus, so shell.currentWidget stays null).
_NB = "[...window.jupyterapp.shell.widgets('main')].find(w => w.sessionContext)"
_KERNEL_IDLE = f"{_NB}.sessionContext.session?.kernel?.status === 'idle'"


def check_open_close(browser: Browser, lab: Lab, notebook: Path) -> dict:
    """Open ``notebook`` with its kernel, stay past the autosave, close it; what changed."""
    before = hashlib.sha256(notebook.read_bytes()).hexdigest()
    browser.open(lab.url(notebook.relative_to(ROOT).as_posix()))
    browser.wait(_KERNEL_IDLE, 120, f"the kernel of {notebook.name}")
    time.sleep(3 * AUTOSAVE_S)
    dirty = bool(browser.js(f"{_NB}.context.model.dirty"))
    browser.js(f"{_NB}.sessionContext.shutdown().then(() => true)")
    browser.js(f"(() => {{ const nb = {_NB}; nb.context.model.dirty = false; nb.close();"
               " return true; })()")
    time.sleep(1)
    after = hashlib.sha256(notebook.read_bytes()).hexdigest()
    return {"notebook": notebook.name, "marked_modified": dirty, "file_changed": before != after}


def check_executed(browser: Browser, lab: Lab, notebook: Path, out: Path,
                   anchor: str) -> dict:
    """Open an executed notebook (no kernel runs a cell), scroll to the level-2 or -3 heading
    that contains ``anchor`` and screenshot the outputs there."""
    browser.open(lab.url(notebook.relative_to(ROOT).as_posix()))
    browser.wait("document.querySelectorAll('.jp-OutputArea-output').length > 0", 60,
                 f"outputs of {notebook.name}")
    # JupyterLab renders only the cells near the viewport (its windowing): scroll to the
    # heading as a reader would, then count what is on the page there
    index = browser.js(
        f"{_NB}.content.widgets.findIndex(c => c.model.type === 'markdown' && "
        "c.model.sharedModel.getSource().split('\\n').some(l => /^#{2,3} /.test(l) && "
        f"l.includes({json.dumps(anchor)})))")
    found = index is not None and index >= 0
    if found:
        browser.js(f"(() => {{ const nb = {_NB}.content; nb.activeCellIndex = {index};"
                   f" nb.scrollToItem({index}, 'start'); return true; }})()")
        try:
            browser.wait("document.querySelectorAll('.jp-OutputArea-output img').length > 0",
                         30, f"a figure under {anchor!r} in {notebook.name}")
        except TimeoutError:
            pass
        time.sleep(2)
    images = browser.js("document.querySelectorAll('.jp-OutputArea-output img').length")
    tables = browser.js("document.querySelectorAll('.jp-OutputArea-output table').length")
    shot = out / f"{notebook.stem}_executed.png"
    browser.screenshot(shot)
    return {"notebook": notebook.name, "images": images, "tables": tables,
            "anchor_found": bool(found), "screenshot": str(shot)}


def check_widget(browser: Browser, lab: Lab, out: Path, layout: str) -> dict:
    """Run notebook 04's first cells and its watch widget in a copy; type ``layout``, press
    Watch, wait for the video."""
    src = ROOT / "notebooks" / "04_ensembles_failures.ipynb"
    folder = Path(tempfile.mkdtemp(prefix="browser_", dir=ROOT / "scratch"))
    copy = folder / src.name
    shutil.copy(src, copy)
    try:
        browser.open(lab.url(copy.relative_to(ROOT).as_posix()))
        browser.wait(_KERNEL_IDLE, 120, "the kernel of notebook 04")
        cells = browser.js(f"{_NB}.content.widgets.map(c => c.model.sharedModel.getSource())")
        widget = next(i for i, s in enumerate(cells) if "watch.widget(" in s)
        for i in (1, 2, 3, widget):  # imports, parameters, configs, the widget
            browser.js(f"(() => {{ const nb = {_NB}; window.jupyterapp.shell.activateById(nb.id);"
                       f" nb.content.activeCellIndex = {i}; return window.jupyterapp.commands"
                       ".execute('notebook:run-cell').then(() => true); })()")
            browser.wait(f"{_NB}.content.widgets[{i}].model.executionCount !== null && "
                         f"{_KERNEL_IDLE}", 300, f"cell {i} of notebook 04")
        browser.wait("!!document.querySelector('.widget-button')", 60, "the Watch button")
        browser.js(
            "(() => { const t = document.querySelector('.widget-text input');"
            f" t.value = {json.dumps(layout)};"
            " t.dispatchEvent(new Event('input', {bubbles: true}));"
            " t.dispatchEvent(new Event('change', {bubbles: true}));"
            " t.dispatchEvent(new KeyboardEvent('keydown', {key: 'Enter', bubbles: true}));"
            " return true; })()")
        time.sleep(1)
        browser.js("document.querySelector('.widget-button').click(); true")
        browser.wait("!!document.querySelector('.jp-OutputArea-output video')", 600,
                     "the watch video")
        browser.js("document.querySelector('.jp-OutputArea-output video')"
                   ".scrollIntoView({block: 'center'}); true")
        time.sleep(2)
        text = browser.js("[...document.querySelectorAll('.widget-output pre')]"
                          ".map(e => e.textContent).join('\\n')")
        shot = out / "04_watch_widget.png"
        browser.screenshot(shot)
        browser.js(f"{_NB}.sessionContext.shutdown().then(() => true)")
        return {"layout": layout, "video_shown": True, "printed": text, "screenshot": str(shot)}
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "scratch" / "browser"))
    ap.add_argument("--layout", default="ab cd", help="what the widget check types")
    ap.add_argument("--skip", nargs="*", default=[], choices=("open_close", "executed",
                                                              "widget"))
    args = ap.parse_args(argv)
    if chromium() is None:
        print("no Chromium: apt-get install chromium", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (ROOT / "scratch").mkdir(exist_ok=True)
    report: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        lab = Lab(Path(tmp))
        browser = Browser(Path(tmp))
        try:
            if "open_close" not in args.skip:
                report["open_close"] = [check_open_close(browser, lab, nb) for nb in
                                        sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))]
            if "executed" not in args.skip:
                executed = ROOT / "notebooks" / "executed" / "03_stacking.ipynb"
                report["executed"] = (check_executed(browser, lab, executed, out, "Figure 3")
                                      if executed.exists() else {"missing": str(executed)})
            if "widget" not in args.skip:
                report["widget"] = check_widget(browser, lab, out, args.layout)
        finally:
            browser.close()
            lab.close()
    ok = all(not (r["marked_modified"] or r["file_changed"])
             for r in report.get("open_close", []))
    ex = report.get("executed", {})
    ok = ok and ("executed" in args.skip or (ex.get("images", 0) > 0 and ex.get("anchor_found")))
    ok = ok and ("widget" in args.skip or report.get("widget", {}).get("video_shown", False))
    report["ok"] = ok
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
