"""Screenshots of web pages (saved or live Meshcat pages) in headless Chromium.

Chromium is driven over its DevTools protocol on a pipe (``--remote-debugging-pipe``: commands on the
child's file descriptor 3, replies on 4, each a JSON text ended by a NUL byte), so no web-socket client
and no driver program are needed. A page is captured once its pixels stop changing: a Meshcat page draws
its scene after it loads (a saved page decodes it, a live page receives it from the server), so the load
event alone would capture an empty view.

Needs a Chromium executable (Debian's ``chromium`` package; :func:`find_chromium`). WebGL runs on
SwiftShader, Chromium's CPU renderer, so no display and no GPU are needed.
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

#: Executable names tried in order by :func:`find_chromium`.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

# Headless, software WebGL, and nothing that reaches for the network on its own (a closed network makes
# Chromium's background services retry without end).
_FLAGS = (
    "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
    "--no-first-run", "--no-default-browser-check", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--disable-extensions", "--mute-audio", "--remote-debugging-pipe",
)


class BrowserError(RuntimeError):
    """Chromium is missing, did not start, or did not answer."""


def find_chromium() -> str | None:
    """The path of a Chromium executable (``$DRAKE_GRASP_CHROMIUM`` first), or None."""
    override = os.environ.get("DRAKE_GRASP_CHROMIUM")
    if override:
        return override if shutil.which(override) else None
    for name in CHROMIUM_NAMES:
        if path := shutil.which(name):
            return path
    return None


def _high_fd(fd: int) -> int:
    """A copy of ``fd`` numbered 10 or above (so that the child's 3 and 4 can be set without clashes)."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


class HeadlessChromium:
    """One headless Chromium process; :meth:`screenshot` opens a page in a new tab and captures it.

    Use as a context manager::

        with HeadlessChromium(width=800, height=600) as browser:
            rgb = browser.screenshot("file:///tmp/page.html")   # (600, 800, 3) uint8

    Parameters
    ----------
    executable : path of Chromium (default :func:`find_chromium`).
    width, height : the page's viewport in pixels.
    timeout : seconds to wait for any one reply of Chromium.
    """

    def __init__(self, executable: str | None = None, *, width: int = 800, height: int = 600, timeout: float = 60.0):
        self.executable = executable or find_chromium()
        if not self.executable:
            raise BrowserError("no Chromium found (install Debian's chromium package, or set DRAKE_GRASP_CHROMIUM)")
        if width < 16 or height < 16:
            raise ValueError(f"the viewport must be at least 16 x 16 pixels, got {width} x {height}")
        self.width, self.height, self.timeout = int(width), int(height), float(timeout)
        self._process: subprocess.Popen | None = None
        self._next_id = 0
        self._buffer = b""

    # --- process ---------------------------------------------------------------------------------

    def __enter__(self) -> "HeadlessChromium":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        if self._process is not None:
            raise BrowserError("the browser is already running")
        self._profile = tempfile.TemporaryDirectory(prefix="drake_grasp_chromium_")
        # Chromium's own log goes to a file: a pipe nobody reads would fill and block it.
        self._log = open(Path(self._profile.name) / "chromium.log", "w+b")
        child_in, self._to_child = (_high_fd(fd) for fd in os.pipe())
        self._from_child, child_out = (_high_fd(fd) for fd in os.pipe())
        # bash maps the pipe ends to the descriptors 3 and 4 Chromium expects, then becomes Chromium (a
        # preexec_fn would do the same but is unsafe in a process with threads, such as Meshcat's; dash
        # cannot name descriptors above 9).
        script = f'exec "$@" 3<&{child_in} 4>&{child_out} {child_in}<&- {child_out}>&-'
        command = [self.executable, *_FLAGS, f"--user-data-dir={self._profile.name}",
                   f"--window-size={self.width},{self.height}", "about:blank"]
        try:
            self._process = subprocess.Popen([shutil.which("bash") or "/bin/bash", "-c", script, "chromium", *command],
                                             pass_fds=(child_in, child_out), stdin=subprocess.DEVNULL,
                                             stdout=subprocess.DEVNULL, stderr=self._log)
        except OSError as exc:
            for fd in (self._to_child, self._from_child):
                os.close(fd)
            self._log.close()
            self._profile.cleanup()
            raise BrowserError(f"could not start {self.executable}: {exc}") from exc
        finally:
            os.close(child_in)
            os.close(child_out)
        try:
            self._call("Browser.getVersion")
        except BrowserError:
            self.close()
            raise

    def close(self) -> None:
        if self._process is None:
            return
        try:
            if self._process.poll() is None:
                self._send("Browser.close")
                self._process.wait(timeout=10)
        except (BrowserError, OSError, subprocess.TimeoutExpired):
            self._process.kill()
            self._process.wait()
        finally:
            for fd in (self._to_child, self._from_child):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._log.close()
            self._process = None
            self._profile.cleanup()

    # --- protocol --------------------------------------------------------------------------------

    def _send(self, method: str, params: dict | None = None, session: str | None = None) -> int:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        try:
            os.write(self._to_child, json.dumps(message).encode() + b"\0")
        except BrokenPipeError as error:
            raise BrowserError(f"Chromium exited ({self._stderr_tail()})") from error
        return self._next_id

    def _call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send a command and return its result (events that arrive meanwhile are dropped)."""
        wanted = self._send(method, params, session)
        deadline = time.monotonic() + self.timeout
        while True:
            while b"\0" in self._buffer:
                text, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(text)
                if reply.get("id") == wanted:
                    if "error" in reply:
                        raise BrowserError(f"{method}: {reply['error'].get('message', reply['error'])}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"Chromium did not answer {method} within {self.timeout:.0f} s")
            ready, _, _ = select.select([self._from_child], [], [], left)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise BrowserError(f"Chromium exited ({self._stderr_tail()})")
                self._buffer += chunk

    def _stderr_tail(self) -> str:
        """The exit code and the last lines of Chromium's log (after its pipe closed, it is exiting)."""
        try:
            code = self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            code = "none yet"
        self._log.flush()
        self._log.seek(0)
        tail = self._log.read().decode(errors="replace").strip().splitlines()[-3:]
        return f"exit code {code}" + (": " + " | ".join(tail) if tail else "")

    # --- pages -----------------------------------------------------------------------------------

    def screenshot(self, url: str | Path, *, interval: float = 1.0, min_wait: float = 2.0,
                   max_wait: float = 45.0, still_for: int = 2, require_drawn: bool = True) -> np.ndarray:
        """Open ``url`` (a URL, or a path of a local file) in a new tab and capture it once it is still.

        Parameters
        ----------
        url : ``http://...``, ``file://...`` or a path of a local page.
        interval : seconds between captures.
        min_wait : capture no earlier than this many seconds after opening.
        max_wait : give up waiting for stillness after this many seconds and return the last capture.
        still_for : the page is still when this many captures in a row equal the one before.
        require_drawn : a capture of one colour (nothing drawn yet) never counts as still; False for a page
            that is one colour.

        Returns
        -------
        (height, width, 3) uint8 RGB image.
        """
        from PIL import Image

        if self._process is None:
            raise BrowserError("the browser is not running: use it in a `with` block or call start()")
        if isinstance(url, Path) or not str(url).partition(":")[1] or len(str(url).partition(":")[0]) == 1:
            path = Path(url).resolve()
            if not path.is_file():
                raise FileNotFoundError(f"no page at {path}")
            url = path.as_uri()
        target = self._call("Target.createTarget", {"url": str(url)})
        try:
            session = self._call("Target.attachToTarget", {"targetId": target["targetId"], "flatten": True})["sessionId"]
            self._call("Emulation.setDeviceMetricsOverride", {"width": self.width, "height": self.height,
                                                              "deviceScaleFactor": 1, "mobile": False}, session)
            start, previous, repeats = time.monotonic(), None, 0
            while True:
                time.sleep(interval)
                png = base64.b64decode(self._call("Page.captureScreenshot", {"format": "png"}, session)["data"])
                waited = time.monotonic() - start
                repeats = repeats + 1 if png == previous else 0
                drawn = not require_drawn or _has_content(png)
                if (repeats >= still_for and drawn and waited >= min_wait) or waited >= max_wait:
                    break
                previous = png
        finally:
            self._call("Target.closeTarget", {"targetId": target["targetId"]})
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _has_content(png: bytes) -> bool:
    """Whether a PNG capture shows more than one colour."""
    from PIL import Image

    lo, hi = zip(*Image.open(io.BytesIO(png)).convert("RGB").getextrema())
    return lo != hi


def changed_pixels(a: np.ndarray, b: np.ndarray, threshold: int = 24) -> np.ndarray:
    """(H, W) bool: where two (H, W, 3) uint8 images differ by more than ``threshold`` in some channel."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"images differ in size: {a.shape} and {b.shape}")
    return np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=-1) > threshold
