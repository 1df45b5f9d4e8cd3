"""A study driven one rollout at a time gives the learning curve of the simulator run
``torch-pepper bukin|arm --trials 1 --algos A --seed s``, bit for bit, for every registry
algorithm; and so does a study driven through the command line (JSON through subprocesses).

The study records the mean after every update; the test evaluates those means on the
simulator exactly as the run evaluates its mean policy."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch

pytest.importorskip("optuna")

from optuna.storages import InMemoryStorage

from torch_pepper.envs import ArmTrackingEnv, BukinEnv
from torch_pepper.names import installed
from torch_pepper.search import REGISTRY, episode_returns
from torch_pepper.study import PolicyStudy, StudySpec
from torch_pepper.study.report import history

ROOT = Path(__file__).resolve().parents[2]
SEED, ITERATIONS, ROLLOUTS = 3, 3, 6
ALGOS = installed(tuple(REGISTRY))


def _cli_run(task: str, out: Path, *extra: str) -> dict:
    cmd = [sys.executable, "-m", "torch_pepper", task, "--trials", "1", "--algos", ",".join(ALGOS), "--seed",
           str(SEED), "--iterations", str(ITERATIONS), "--rollouts", str(ROLLOUTS), "--out", str(out),
           "--no-progress", "--threads", "1", *extra]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=300)
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    """Both simulator runs, side by side (two cores)."""
    base = tmp_path_factory.mktemp("runs")
    with ThreadPoolExecutor(2) as pool:
        bukin = pool.submit(_cli_run, "bukin", base / "bukin")
        arm = pool.submit(_cli_run, "arm", base / "arm", "--elites", "3", "--workers", "1")
        return {"bukin": bukin.result(), "arm": arm.result()}


def bukin_spec(config: dict, algo: str) -> StudySpec:
    # the bukin command's initial mean of trial 0: x uniform in [-15, -5], y in [-3, 3]
    g = torch.Generator().manual_seed(config["seed"])
    x, y = -15.0 + 10.0 * torch.rand(1, generator=g), -3.0 + 6.0 * torch.rand(1, generator=g)
    mean0 = torch.stack([x, y], -1)[0].to(torch.float64).unsqueeze(-1)  # (2, 1)
    return StudySpec(action_dim=2, steps=1, features=[[1.0]], algo=algo, rollouts=config["rollouts"],
                     elites=config["elites"], init_variance=config["init_variance"], seed=config["seed"],
                     latent_dim=config["latent_dim"], temperature=config["temperature"],
                     variance_floor=config["variance_floor"], mean0=mean0.tolist(), dtype="float64")


def arm_spec(config: dict, algo: str) -> StudySpec:
    return StudySpec(action_dim=26, steps=50, bases=19, algo=algo, rollouts=config["rollouts"],
                     elites=config["elites"], init_variance=config["init_variance"], seed=config["seed"],
                     latent_dim=config["latent_dim"], variance_floor=config["variance_floor"], credit="features")


TASKS = {
    "bukin": (bukin_spec, lambda: BukinEnv(dtype=torch.float64)),
    "arm": (arm_spec, lambda: ArmTrackingEnv(num_joints=26, horizon=50, num_features=19)),
}


def play(env, theta: list, dtype) -> list[float]:
    """One rollout on the simulator: its per-step rewards."""
    td = env.episode(torch.tensor(theta, dtype=dtype).reshape(1, 1, *torch.tensor(theta).shape))
    return td["next", "reward"].reshape(-1).tolist()


def curve(env, means: list, dtype) -> list[float]:
    """Each mean's return, evaluated as the simulator run evaluates its mean policy."""
    out = []
    for m in means:
        td = env.episode(torch.tensor(m, dtype=dtype).reshape(1, 1, len(m), len(m[0])))
        out.append(float(episode_returns(td).mean(-1)[0]))
    return out


@pytest.mark.parametrize("task", list(TASKS))
def test_study_equals_simulator_run(task, runs, tmp_path):
    torch.set_num_threads(1)
    results = runs[task]
    assert results["config"]["estep"] == "new-mean" and results["config"]["trials"] == 1
    make_spec, make_env = TASKS[task]
    env = make_env()
    differ = []
    for algo in ALGOS:
        spec = make_spec(results["config"], algo)
        # in memory: the state still goes through its storage form (torch.save, base64) at every
        # update; the command-line test below drives an SQLite file
        study = PolicyStudy.create(f"{task}-{algo}", spec, InMemoryStorage())
        for _ in range(ITERATIONS * ROLLOUTS):
            r = study.ask()
            study.tell(r.id, play(env, r.theta, spec.torch_dtype))
        assert study.updates == list(range(ITERATIONS))
        got = curve(env, history(study)["means"], spec.torch_dtype)
        want = results["algorithms"][algo]["return_mean"]
        assert len(got) == len(want) == ITERATIONS + 1
        if got != want:
            differ.append(f"{algo}: {got} vs {want}")
    assert not differ, "\n".join(differ)


def _cli(*args: str, stdin: str | None = None) -> dict:
    proc = subprocess.run([sys.executable, "-m", "torch_pepper", "study", *args], cwd=ROOT, input=stdin,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout) if proc.stdout.strip() else {}


def test_cli_study_equals_simulator_run(runs, tmp_path):
    """pepper-adaptive on the Bukin function, its first two iterations: every ask and tell a
    subprocess with JSON, two such robots at once (two cores)."""
    config = runs["bukin"]["config"]
    spec = bukin_spec(config, "pepper-adaptive").to_dict()
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({k: spec[k] for k in ("features", "mean0", "dtype", "latent_dim", "temperature",
                                                          "variance_floor")}))
    url = f"sqlite:///{tmp_path}/cli.db"
    _cli("create", "b", "--storage", url, "--action-dim", "2", "--steps", "1", "--algo", "pepper-adaptive",
         "--rollouts", str(ROLLOUTS), "--elites", str(config["elites"]), "--init-variance",
         repr(config["init_variance"]), "--seed", str(SEED), "--spec", str(spec_file))
    env = BukinEnv(dtype=torch.float64)

    def robot(n: int) -> None:
        """``n`` rollouts: ``tell --ask`` tells one and hands out the next (``ask`` where none was free)."""
        r = None
        for _ in range(n):
            r = r or _cli("ask", "b", "--storage", url)
            told = {"id": r["id"], "rewards": play(env, r["theta"], torch.float64)}
            r = _cli("tell", "b", "--storage", url, "--ask", stdin=json.dumps(told))["next"]
        if r is not None:  # the rollout handed out with the last tell: back for the other robot
            _cli("fail", "b", "--storage", url, "--id", str(r["id"]), "--reason", "robot stopped")

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(robot, [ROLLOUTS, ROLLOUTS]))
    _cli("export", "b", "--storage", url, "--out", str(tmp_path / "export"))
    exported = json.loads((tmp_path / "export" / "results.json").read_text())
    means = exported["algorithms"]["pepper-adaptive"]["means"]
    assert len(means) == 3  # the initial mean and the two updates'
    assert curve(env, means, torch.float64) == runs["bukin"]["algorithms"]["pepper-adaptive"]["return_mean"][:3]
