"""Headless Chromium for the dashboard's browser test and benchmark.

Chromium runs as its own process group with a fresh profile and the flags that keep it
off the network; Playwright attaches over the DevTools protocol. Every wait has a
deadline, and :meth:`Chromium.close` ends the whole group whatever state it is in.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--disable-default-apps",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
]


def find_chromium() -> str | None:
    """The Chromium binary, if this machine has one."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    """One headless Chromium; ``with Chromium() as c: page = c.open(url)``."""

    def __init__(
        self,
        binary: str | None = None,
        width: int = 1400,
        height: int = 850,
        cpus: set[int] | None = None,
    ):
        self.binary = binary or find_chromium()
        self.cpus = cpus
        if self.binary is None:
            raise FileNotFoundError("no chromium on PATH")
        self.size = (width, height)
        self.profile = Path(tempfile.mkdtemp(prefix="dispatcher-chromium-"))
        self.proc: subprocess.Popen[bytes] | None = None
        self._pw: Any = None
        self.browser: Any = None

    def __enter__(self) -> Chromium:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, timeout: float = 30.0) -> None:
        """Launch Chromium and attach Playwright to it."""
        from playwright.sync_api import sync_playwright

        cpus = self.cpus

        self.proc = subprocess.Popen(
            [
                str(self.binary),
                *FLAGS,
                f"--user-data-dir={self.profile}",
                f"--window-size={self.size[0]},{self.size[1]}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None,
        )
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while not port_file.exists() or not port_file.read_text().strip():
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.proc.returncode}")
            if time.monotonic() > deadline:
                raise TimeoutError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.connect_over_cdp(
            f"http://127.0.0.1:{port}", timeout=timeout * 1000
        )

    def open(self, url: str, timeout: float = 30.0) -> Any:
        """A new page at ``url``."""
        context = self.browser.contexts[0]
        page = context.new_page()
        page.set_viewport_size({"width": self.size[0], "height": self.size[1]})
        page.goto(url, timeout=timeout * 1000)
        return page

    def close(self) -> None:
        """Detach, then end Chromium's process group."""
        try:
            if self.browser is not None:
                self.browser.close()
        except Exception:
            pass
        try:
            if self._pw is not None:
                self._pw.stop()
        except Exception:
            pass
        self.browser = self._pw = None
        if self.proc is not None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(5.0)
                    break
                except subprocess.TimeoutExpired:
                    continue
            self.proc = None
        shutil.rmtree(self.profile, ignore_errors=True)
