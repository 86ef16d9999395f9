"""The live web viewer (``nis-slam run --viewer``) in a real headless Chromium.

``nis-slam run`` on a tiny synthetic room (mapped at its ground-truth poses) streams to Rerun's web viewer, served from the
rerun-sdk wheel (no network), and keeps serving after the run (``--viewer-hold``). Debian's
chromium opens the page (DevTools over a pipe, tests/headless_browser.py), waits until it
has drawn, and the screenshot shows the trajectory (its orange line) and the semantic mesh
(pixels of the scene's class colours) in the 3-D view; the page is Rerun's viewer. The
screenshot is kept as ``viewer.png`` in the test's folder (the README's picture).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE.parent))

from headless_browser import HeadlessBrowser, chromium_path, rerun_view_drawn  # noqa: E402

TINY = {
    "seed": 0, "threads": 1,
    "encoding": {"log2_hashmap_size": 12},
    "mapping": {"iterations": 8, "first_frame_iterations": 40, "rays": 256, "rays_per_keyframe": 256,
                "keyframe_every": 4, "mesh_voxel_size": 0.1},
    "tracking": {"iterations": 8, "rays": 256},
    "render": {"n_uniform": 16, "n_surface": 8},
}
def test_run_viewer_draws_the_mesh_and_trajectory(tmp_path):
    from nis_slam_core.synthetic import generate_scene

    assert chromium_path() is not None, "chromium is not installed (apt-get install chromium)"
    generate_scene(tmp_path / "room", seed=3, n_frames=12, width=80, height=60, room_size=(4, 3.5, 2.6), fps=6.0)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    port = 20000 + (os.getpid() * 7) % 20000
    run = subprocess.Popen(
        [sys.executable, "-m", "nis_slam_core", "run", str(tmp_path / "room"), "--out", str(tmp_path / "out"),
         "--config", str(tmp_path / "tiny.yaml"), "--gt-poses", "--viewer", "--viewer-port", str(port), "--viewer-hold", "120"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=open(tmp_path / "run.log", "w"), text=True)
    try:
        url = json.loads(run.stdout.readline())["viewer"]
        assert url.startswith(f"http://127.0.0.1:{port}/?url=")
        deadline = time.monotonic() + 240
        while "serving the finished run" not in (tmp_path / "run.log").read_text():
            assert run.poll() is None and time.monotonic() < deadline, (tmp_path / "run.log").read_text()[-3000:]
            time.sleep(0.5)
        shot = tmp_path / "viewer.png"
        with HeadlessBrowser(1280, 800) as browser:
            browser.open(url)
            found = rerun_view_drawn(browser, shot)
            title = browser.evaluate("document.title")
    finally:
        run.terminate()
        run.wait(30)
    print(json.dumps(found | {"title": title, "screenshot": str(shot)}))
    assert title == "Rerun Viewer"
    assert 20 < found["trajectory"] < 0.05 * found["pixels"], found  # the orange trajectory line
    assert found["mesh"] > 0.01 * found["pixels"], found  # the semantic mesh's class colours
