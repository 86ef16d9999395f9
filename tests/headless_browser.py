"""A real headless Chromium (Debian's ``chromium``) driven over the DevTools protocol on a
pipe (``--remote-debugging-pipe``: NUL-terminated JSON on fds 3 and 4), for tests that look
at a web page as a person would: open it, wait in real time for it to draw, evaluate
JavaScript, take a screenshot. No websocket library and no browser download needed.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path


class BrowserError(RuntimeError):
    pass


def chromium_path() -> str | None:
    """The browser binary (Debian's launcher script /usr/bin/chromium execs it)."""
    debian = Path("/usr/lib/chromium/chromium")
    return str(debian) if debian.is_file() else shutil.which("chromium") or shutil.which("chromium-browser")


def _high_fd(fd: int) -> int:
    import fcntl

    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


class HeadlessBrowser:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, width: int = 1280, height: int = 800, timeout: float = 60.0):
        exe = chromium_path()
        if exe is None:
            raise BrowserError("chromium is not installed (apt-get install chromium)")
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="nis_chromium_")
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()
        # the child's ends above 4, so that moving them onto 3 and 4 never closes one of them
        to_chrome_r, from_chrome_w = (_high_fd(fd) for fd in (to_chrome_r, from_chrome_w))

        # the protocol's fixed fds: 3 = commands in, 4 = replies out (set by the shell's exec)
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{to_chrome_r} 4>&{from_chrome_w} {to_chrome_r}<&- {from_chrome_w}>&-',
             exe, "--headless=new", "--no-sandbox", "--remote-debugging-pipe", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-first-run", "--disable-extensions",
             f"--user-data-dir={self.profile}", f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(Path(self.profile) / "stderr.log", "w"),
            pass_fds=(to_chrome_r, from_chrome_w))
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0
        self.console: list[str] = []
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Runtime.enable", session=True)

    def __enter__(self) -> "HeadlessBrowser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        for fd in (self._to_chrome, self._from_chrome):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)

    def _read_message(self, deadline: float) -> dict:
        import select

        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError("no answer from chromium in time")
            ready, _, _ = select.select([self._from_chrome], [], [], left)
            if ready:
                chunk = os.read(self._from_chrome, 1 << 20)
                if not chunk:
                    raise BrowserError(f"chromium closed its pipe (exit {self.proc.poll()})")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, session: bool = False, **params) -> dict:
        """Send one DevTools command (to the page's session with ``session``) and return its
        result; BrowserError for a protocol error or no answer within the timeout."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("method") == "Runtime.consoleAPICalled":
                self.console.append(" ".join(str(a.get("value", a.get("description", "")))
                                             for a in reply["params"].get("args", [])))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def open(self, url: str) -> None:
        self.call("Page.navigate", session=True, url=url)

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", session=True, format="png")["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path


TRAJECTORY_RGB = (255, 140, 0)  # the viewer's trajectory line


def rerun_view_drawn(browser: HeadlessBrowser, shot: Path, tries: int = 30, period: float = 2.0) -> dict[str, int]:
    """Screenshot Rerun's page every ``period`` s until its 3-D view (the left 70 %) shows the
    trajectory (orange pixels, under 5 % of the view) and a mesh (other saturated pixels, over
    1 %), at most ``tries`` times; the counts of the last screenshot."""
    import cv2
    import numpy as np

    found: dict[str, int] = {}
    for _ in range(tries):  # WASM start-up and software rendering take a while
        time.sleep(period)
        img = cv2.cvtColor(cv2.imread(str(browser.screenshot(shot))), cv2.COLOR_BGR2RGB)
        view = img[60:, : int(0.7 * img.shape[1])].astype(int)
        orange = int((np.abs(view - np.asarray(TRAJECTORY_RGB)).max(axis=-1) <= 30).sum())
        saturated = int((view.max(-1) - view.min(-1) > 40).sum())
        found = {"trajectory": orange, "mesh": saturated - orange, "pixels": view.shape[0] * view.shape[1]}
        if 20 < orange < 0.05 * found["pixels"] and found["mesh"] > 0.01 * found["pixels"]:
            break
    return found
