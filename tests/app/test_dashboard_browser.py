"""The dashboard in a real browser: headless Chromium opens the page of a running
``dispatcher serve``, and the screenshot's pixels show the 3D view rendered."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.dashboard import STAGE_COLORS
from tests.chromium import Chromium, find_chromium

KEY = "browser-test-key-0123456789"
AUTH = {"Authorization": f"Bearer {KEY}"}
SCENARIO = {
    "name": "dashboard-small",
    "map": {"width": 20.0, "height": 10.0, "racks": [[6.0, 6.0, 14.0, 7.0]]},
    "robots": [
        {"id": "r1", "pose": [3.0, 3.0, 0.0]},
        {"id": "r2", "pose": [6.0, 3.0, 1.57]},
        {"id": "r3", "pose": [9.0, 3.0, 3.14]},
    ],
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def service(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """``dispatcher serve`` on a small scenario: (API URL, dashboard URL)."""
    scenario = tmp_path / "small.json"
    scenario.write_text(json.dumps(SCENARIO))
    api, dash = _free_port(), _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--scenario",
            str(scenario),
            "--port",
            str(api),
            "--dashboard-port",
            str(dash),
            "--database",
            f"sqlite:///{tmp_path / 'd.db'}",
        ],
        env={**os.environ, "DISPATCHER_API_KEY": KEY},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{api}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                out = proc.stdout.read().decode() if proc.stdout else ""
                pytest.fail(f"dispatcher serve did not come up:\n{out}")
            time.sleep(0.2)
        yield base, f"http://127.0.0.1:{dash}"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def _hue_mask(img: np.ndarray, rgb: tuple[int, int, int], tol: float) -> np.ndarray:
    """Pixels whose hue is within ``tol`` degrees of ``rgb``'s and that are as
    saturated as shading leaves a lit surface of that colour."""
    import colorsys

    h0, s0, _ = colorsys.rgb_to_hsv(*(c / 255 for c in rgb))
    x = img[..., :3].astype(float) / 255
    mx, mn = x.max(axis=2), x.min(axis=2)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0)
    d = np.maximum(mx - mn, 1e-9)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    hue = (
        np.select(
            [mx == r, mx == g],
            [((g - b) / d) % 6, (b - r) / d + 2],
            (r - g) / d + 4,
        )
        / 6
    )
    dh = np.abs(hue - h0)
    dh = np.minimum(dh, 1 - dh) * 360
    return (dh < tol) & (sat > 0.6 * s0) & (mx > 0.25)


def test_dashboard_renders_in_headless_chromium(
    service: tuple[str, str], tmp_path: Path
) -> None:
    if find_chromium() is None:
        if os.environ.get("DISPATCHER_REQUIRE_BROWSER"):
            pytest.fail("no chromium on PATH, and CI installs it")
        pytest.skip("no chromium on PATH (apt-get install chromium)")
    from PIL import Image

    base, url = service
    # one robot offline (red), one driving a task (blue), one idle
    assert httpx.post(f"{base}/v1/robots/r3/offline", headers=AUTH).status_code == 200
    r = httpx.post(
        f"{base}/v1/tasks",
        headers=AUTH,
        json={
            "pickup": {"x": 18.0, "y": 2.0},
            "dropoff": {"x": 2.0, "y": 9.0},
            "priority": 90,
            "assign_to": ["r1"],
        },
    )
    assert r.status_code == 201, r.text
    shot = tmp_path / "dashboard.png"
    with Chromium() as browser:
        page = browser.open(url)
        page.wait_for_selector("canvas", timeout=30_000)
        page.wait_for_function(
            "document.body.innerText.includes('Robots by state')", timeout=30_000
        )
        page.wait_for_function(
            "document.body.innerText.includes('offline 1')", timeout=30_000
        )
        time.sleep(3.0)  # a few frames of the live view
        with_text = page.inner_text("body")
        page.screenshot(path=str(shot))
    saved = os.environ.get("DISPATCHER_SCREENSHOT")
    if saved:
        shutil.copy(shot, saved)
    print(f"screenshot: {shot}")
    assert "Tasks by status" in with_text and "Queue depth" in with_text
    img = np.asarray(Image.open(shot).convert("RGB"))
    view = img[:, : img.shape[1] - 450]  # the 3D view, left of the panel
    assert len(np.unique(view.reshape(-1, 3), axis=0)) > 50, "3D view is blank"
    offline = int(_hue_mask(view, STAGE_COLORS["offline"], 8).sum())
    busy = int(  # driving to the pickup (blue), or carrying by then (green)
        _hue_mask(view, STAGE_COLORS["to_pickup"], 8).sum()
        + _hue_mask(view, STAGE_COLORS["carrying"], 8).sum()
    )
    assert offline > 30, f"no offline-red robot in the view ({offline} px)"
    assert busy > 30, f"no busy-blue robot in the view ({busy} px)"
