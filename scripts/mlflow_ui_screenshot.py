"""Open an experiment's runs table in the MLflow UI with headless Chromium, nested runs expanded.

Writes a PNG screenshot and prints JSON naming the runs the page rendered (run id -> name), so a test
can compare them with what the tracking server holds.

    python scripts/mlflow_ui_screenshot.py --tracking-uri http://127.0.0.1:5000 [--experiment clear]
        [--out results/ui/mlflow_runs.png] [--dom-out page.html]

Chromium is Debian's package (`make chromium`); browser downloads are not possible here. Why the
DevTools protocol and not ``chromium --screenshot``: MLflow's runs table collapses child runs under
their parent, and the only way to show them is to click the parent's expander, after the table has
rendered. The protocol runs over ``--remote-debugging-pipe`` (fds 3 and 4), so no port is opened and
no websocket client is needed. The URL is MLflow 3.18's runs table (``/#/experiments/<id>/runs``);
the experiment's default page is the GenAI view.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere: the repo's clear package
    sys.path.insert(0, str(ROOT))

from clear.atomic import atomic_output  # noqa: E402

DEFAULT_OUT = ROOT / "results" / "ui" / "mlflow_runs.png"
# Rows of MLflow's runs table (AG Grid): the run-name cell links to the run and holds the expander
# of a parent run (MLflow 3.18's RunNameCellRenderer).
RENDERED_RUNS_JS = """
(() => {
  const runs = {};
  for (const a of document.querySelectorAll('[role="row"] a[href*="/runs/"]')) {
    const id = a.getAttribute('href').split('/runs/')[1].split(/[/?]/)[0];
    const name = a.textContent.trim();
    if (id && name) runs[id] = name;
  }
  return JSON.stringify(runs);
})()
"""
EXPAND_JS = """
(() => {
  window.__clearExpanded = window.__clearExpanded || new Set();
  let clicked = 0;
  for (const button of document.querySelectorAll('button[data-component-id*="runnamecellrenderer"]')) {
    const link = button.closest('[role="row"]')?.querySelector('a[href*="/runs/"]');
    const key = link && link.getAttribute('href');
    if (key && !window.__clearExpanded.has(key)) {
      window.__clearExpanded.add(key);
      button.click();
      clicked += 1;
    }
  }
  return clicked;
})()
"""
# The MLflow Assistant side panel takes a quarter of the page; close it if it is open.
CLOSE_ASSISTANT_JS = """
(() => {
  const close = document.querySelector('button[data-component-id="mlflow.assistant.chat_panel.close"]');
  if (close) close.click();
  return Boolean(close);
})()
"""


class DevTools:
    """Chromium's DevTools protocol over ``--remote-debugging-pipe``: NUL-terminated JSON messages."""

    def __init__(self, chromium: str, width: int, height: int):
        self.width, self.height = width, height
        self.profile = tempfile.mkdtemp(prefix="clear-chromium-")
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def pipe_fds() -> None:  # in the child, before exec: Chromium reads fd 3 and writes fd 4
            high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_chrome_r, from_chrome_w)]
            os.dup2(high[0], 3)
            os.dup2(high[1], 4)

        self.proc = subprocess.Popen(
            [
                chromium,
                "--headless=new",
                "--no-sandbox",  # root in a container: Chromium's sandbox needs user namespaces
                "--disable-gpu",
                "--hide-scrollbars",
                "--no-first-run",
                f"--user-data-dir={self.profile}",
                f"--window-size={width},{height}",
                "--remote-debugging-pipe",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            close_fds=False,  # fds 3 and 4 must survive; Python's own fds are non-inheritable anyway
            preexec_fn=pipe_fds,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buffer = b""
        self._next_id = 0
        self.session: str | None = None

    def call(self, method: str, params: dict[str, Any] | None = None, timeout: float = 30.0) -> dict[str, Any]:
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if self.session is not None and not method.startswith(("Target.", "Browser.")):  # page commands
            message["sessionId"] = self.session
        os.write(self._to_chrome, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read(deadline, method)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"chromium {method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self, deadline: float, method: str) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise RuntimeError(f"chromium did not answer {method} (exit status {self.proc.poll()})")
            ready, _, _ = select.select([self._from_chrome], [], [], left)
            if ready:
                chunk = os.read(self._from_chrome, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium closed the DevTools pipe during {method}")
                self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        if "exceptionDetails" in result:
            raise RuntimeError(f"page script failed: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def open(self, url: str) -> None:
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        self.call("Page.enable")
        self.call("Runtime.enable")
        # The viewport itself, not the window (whose frame would take part of --window-size).
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
        )
        self.call("Page.navigate", {"url": url})

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.call("Browser.close", timeout=5)
                self.proc.wait(timeout=10)
        except (RuntimeError, OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        finally:
            os.close(self._to_chrome)
            os.close(self._from_chrome)
            shutil.rmtree(self.profile, ignore_errors=True)


def find_chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise SystemExit("chromium not found: install Debian's package with `make chromium`")


def experiment_runs(tracking_uri: str, experiment: str) -> tuple[str, dict[str, str]]:
    """The experiment's id and its runs (id -> name), through the tracking server's REST API."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        raise SystemExit(f"--experiment: no experiment {experiment!r} at {tracking_uri}")
    runs = client.search_runs([found.experiment_id], max_results=1000)
    return found.experiment_id, {run.info.run_id: run.info.run_name for run in runs}


def wait_for(done: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = done()
        if value:
            return value
        if time.monotonic() > deadline:
            raise RuntimeError(f"the MLflow UI did not {what} within {timeout:.0f} s")
        time.sleep(0.5)


def screenshot_runs(
    tracking_uri: str,
    experiment: str,
    out: Path,
    dom_out: Path | None = None,
    width: int = 1600,
    height: int = 900,
    timeout: float = 60.0,
) -> dict[str, Any]:
    """Render the runs table with every parent expanded; screenshot it and report the rendered runs."""
    experiment_id, stored = experiment_runs(tracking_uri, experiment)
    url = f"{tracking_uri.rstrip('/')}/#/experiments/{experiment_id}/runs"
    devtools = DevTools(find_chromium(), width, height)
    try:
        devtools.open(url)
        wait_for(lambda: json.loads(devtools.evaluate(RENDERED_RUNS_JS)), timeout, "render any run")
        # Expand parents until no new expander appears for 1.5 s (an ablation nests arm -> seed -> stage).
        quiet_rounds, deadline = 0, time.monotonic() + timeout
        while quiet_rounds < 3 and time.monotonic() < deadline:
            quiet_rounds = 0 if devtools.evaluate(EXPAND_JS) else quiet_rounds + 1
            time.sleep(0.5)
        rendered: dict[str, str] = json.loads(devtools.evaluate(RENDERED_RUNS_JS))
        devtools.evaluate(CLOSE_ASSISTANT_JS)
        time.sleep(1.0)  # let the table re-layout to the freed width
        png = base64.b64decode(devtools.call("Page.captureScreenshot", {"format": "png"})["data"])
        with atomic_output(out, suffix=".png") as tmp:
            tmp.write_bytes(png)
        if dom_out is not None:
            with atomic_output(dom_out, suffix=".html") as tmp:
                tmp.write_text(devtools.evaluate("document.documentElement.outerHTML"))
    finally:
        devtools.close()
    return {
        "url": url,
        "experiment_id": experiment_id,
        "screenshot": str(out),
        "rendered_runs": rendered,
        "stored_runs": stored,
        "missing_runs": sorted(set(stored) - set(rendered)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracking-uri", required=True, help="the MLflow server, e.g. http://127.0.0.1:5000")
    parser.add_argument("--experiment", default="clear", help="experiment name (default: clear)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"PNG to write (default: {DEFAULT_OUT})")
    parser.add_argument("--dom-out", type=Path, default=None, help="also write the rendered page's HTML here")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the table to render")
    args = parser.parse_args(argv)
    if not args.tracking_uri.startswith(("http://", "https://")):
        parser.error(f"--tracking-uri: the UI needs an MLflow server URL, got {args.tracking_uri!r}")
    report = screenshot_runs(
        args.tracking_uri, args.experiment, args.out, args.dom_out, args.width, args.height, args.timeout
    )
    print(json.dumps(report, indent=2, sort_keys=True))
    return 1 if report["missing_runs"] else 0


if __name__ == "__main__":
    sys.exit(main())
