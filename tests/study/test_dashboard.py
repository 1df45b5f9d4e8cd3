"""The study seen in a browser: ``optuna-dashboard`` serves it on 127.0.0.1, headless Chromium
loads the study's page (its screenshot must not be blank), and the dashboard's JSON API lists
the rollouts as trials with their iteration attribute."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("optuna")
pytest.importorskip("optuna_dashboard", reason="optuna-dashboard is part of the [study] extra")
CHROMIUM = "/usr/bin/chromium"
if not Path(CHROMIUM).exists():
    pytest.skip(f"{CHROMIUM} is not installed (apt-get install -y chromium; .ci/run does)", allow_module_level=True)

from torch_pepper.study import PolicyStudy, StudySpec

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, wait: float = 30.0) -> dict:
    end = time.monotonic() + wait
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                return json.loads(r.read())
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def test_dashboard_shows_the_rollouts(tmp_path):
    url = f"sqlite:///{tmp_path}/dash.db"
    study = PolicyStudy.create("robot", StudySpec(action_dim=3, steps=5, bases=2, rollouts=4, init_variance=0.05), url)
    for _ in range(10):  # two updates and two rollouts of the third iteration
        r = study.ask()
        study.tell(r.id, [-sum((a - 0.3) ** 2 for a in row) for row in r.actions])
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-c", "import optuna_dashboard, sys; optuna_dashboard.run_server("
                               "sys.argv[1], host='127.0.0.1', port=int(sys.argv[2]))", url, str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        base = f"http://127.0.0.1:{port}"
        summaries = _get(f"{base}/api/studies")["study_summaries"]
        sid = next(s["study_id"] for s in summaries if s["study_name"] == "robot")
        trials = _get(f"{base}/api/studies/{sid}?after=0")["trials"]
        iterations = [next(int(a["value"]) for a in t["user_attrs"] if a["key"] == "iteration") for t in trials]
        assert iterations == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]
        assert all(t["state"] == "Complete" for t in trials)
        shot = tmp_path / "dashboard.png"
        subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={tmp_path / 'chromium'}", "--window-size=1280,900",
                        "--virtual-time-budget=8000", f"--screenshot={shot}", f"{base}/dashboard/studies/{sid}"],
                       check=True, capture_output=True, timeout=120)
    finally:
        server.kill()
        server.wait()
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]  # (900, 1280, 3) in [0, 1]
    colours = {tuple(p) for p in (pixels[::7, ::7] * 255).astype(int).reshape(-1, 3).tolist()}
    assert pixels.std() > 0.05 and len(colours) > 20, "the dashboard's page rendered blank"
