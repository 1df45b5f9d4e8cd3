"""The command line: start-up without torch, the defaults, and every mistake a user can make
ending in one line on stderr, a non-zero exit and no damage to earlier results."""

import json
import math
import os
import shutil
import subprocess
import sys
from importlib import import_module, metadata

import pytest
import torch

from torch_pepper.cli import build_parser, main
from torch_pepper.envs.bukin import BukinEnv
from torch_pepper.experiment import RunConfig, loggers
from torch_pepper.plotting.curves import results_table
from torch_pepper.tasks import TASKS

torch.set_num_threads(1)


TINY = ["--trials", "2", "--iterations", "3", "--no-progress", "--logger", "none"]


def one_line(capsys) -> str:
    """What the command wrote on stderr, asserted to be one ``torch-pepper: ...`` line."""
    err = capsys.readouterr().err
    assert err.startswith("torch-pepper: ") and err.count("\n") == 1, err
    return err


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny Bukin run's folder."""
    out = tmp_path_factory.mktemp("run") / "bukin"
    assert main(["bukin", *TINY, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("name", sorted(TASKS))
def test_defaults_build_the_documented_run_config(name, tmp_path, monkeypatch):
    """The command's defaults are the registry's numbers (the thesis's setups), unchanged."""
    seen = {}

    def fake_run(cfg, out, *, progress=True, resume=False, logger=None, **options):
        seen.update(cfg=cfg, options=options)
        (out / "results.json").parent.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text('{"algorithms": {}}')  # what the table needs of a run's
        return {}

    monkeypatch.setattr(import_module(TASKS[name].module), "run", fake_run)
    env_id = ["Pendulum-v1"] if name == "gym" else []
    assert main([name, *env_id, "--out", str(tmp_path / "o"), "--logger", "none"]) == 0
    deg2 = (math.pi / 180.0) ** 2
    expected = {
        "arm": RunConfig(algos=["pepper", "pepper-isotropic", "power-static", "power-diagonal", "power-full",
                                "power-joint", "cmaes"], trials=30, iterations=200, rollouts=50, elites=25,
                         latent_dim=11, init_variance=15 * deg2, variance_floor=1e-6),
        "nao": RunConfig(algos=["pepper"], trials=1, iterations=30, rollouts=20, elites=5, latent_dim=5,
                         init_variance=0.01, variance_floor=1e-6),
        "bukin": RunConfig(algos=["pepper"], trials=10, iterations=100, rollouts=20, elites=5, latent_dim=1,
                           init_variance=4.0, variance_floor=1e-28, temperature=0.01),
        # None: derived from the env by torch_pepper.train
        "gym": RunConfig(algos=["pepper-adaptive"], trials=1, iterations=100, rollouts=20, elites=None,
                         latent_dim=None, init_variance=None, variance_floor=1e-6, weighting="reps",
                         temperature=None, space=None,
                         extra={"env_id": "Pendulum-v1", "features": "observation", "max_steps": None,
                                "eval_episodes": 1, "common_starts": False}),
    }[name]
    assert seen["cfg"] == expected
    assert seen["options"] == {"arm": {"workers": 2, "cluster": None}, "nao": {"workers": 2, "cluster": None},
                               "bukin": {"cluster": None}, "gym": {"workers": 1, "cluster": None}}[name]


HEAVY = ("torch", "pybullet", "matplotlib", "torchrl", "tensordict")


@pytest.mark.parametrize("argv", [["--help"], ["arm", "--help"], ["--version"]])
def test_help_and_version_import_nothing_heavy(argv):
    code = (
        "import sys\n"
        "from torch_pepper.cli import main\n"
        f"code = main({argv!r})\n"
        f"print('HEAVY', [m for m in {HEAVY!r} if m in sys.modules], code)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.splitlines()[-1] == "HEAVY [] 0", proc.stdout + proc.stderr


def test_version_is_the_package_version(capsys):
    import torch_pepper

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"torch-pepper {metadata.version('torch-pepper')}\n"
    assert torch_pepper.__version__ == metadata.version("torch-pepper")


def test_help_has_no_rest_markup(capsys):
    parser = build_parser()
    texts = [parser.format_help()]
    sub = next(a for a in parser._actions if a.dest == "command")
    texts += [p.format_help() for p in sub.choices.values()]
    for text in texts:
        assert "``" not in text and ":data:" not in text and ":func:" not in text


BAD = [
    (["bukin", "--trials", "0"], "--trials"),
    (["bukin", "--trials", "-1"], "--trials"),
    (["bukin", "--iterations", "-1"], "--iterations"),
    (["bukin", "--algos", ","], "--algos"),
    (["bukin", "--algos", "pepper,foo"], "foo"),
    (["bukin", "--algos", "pepper,pepper"], "--algos"),
    (["bukin", "--variance-floor", "-1"], "--variance-floor"),
    # a floor of 0 let the Bukin run die of a LinAlgError at iteration ~122: refused
    (["bukin", "--variance-floor", "0"], "--variance-floor"),
    (["bukin", "--variance-floor", "nan"], "--variance-floor"),
    (["bukin", "--checkpoint-every", "-1"], "--checkpoint-every"),
    (["bukin", "--checkpoint-every", "nan"], "--checkpoint-every"),
    (["bukin", "--init-variance", "0"], "--init-variance"),
    (["bukin", "--init-variance", "-1"], "--init-variance"),
    (["bukin", "--init-variance", "nan"], "--init-variance"),
    (["bukin", "--init-variance", "inf"], "--init-variance"),
    (["bukin", "--algos", "cmaes", "--init-variance", "0"], "--init-variance"),
    (["bukin", "--latent-dim", "0"], "--latent-dim"),
    (["bukin", "--latent-dim", "3"], "--latent-dim"),
    (["arm", "--latent-dim", "27"], "--latent-dim"),
    (["bukin", "--latent-dim", "two"], "--latent-dim"),
    (["bukin", "--device", "foo"], "device 'foo'"),
    (["bukin", "--temperature", "0"], "--temperature"),
    (["bukin", "--elites", "21"], "elites k=21 must be between 1 and the number of rollouts H=20"),
    (["bukin", "--seed", "-1"], "--seed"),
    (["bukin", "--threads", "0"], "--threads"),
    (["nao", "--workers", "-1"], "--workers"),
    (["bukin", "--workers", "2"], "--workers"),
    (["bukin", "--logger", "print"], "--logger"),
    (["gym"], "gym"),
    ([], "arm,nao,bukin"),
]


@pytest.mark.parametrize("argv, named", BAD, ids=[" ".join(a) or "nothing" for a, _ in BAD])
def test_bad_option_is_one_line_and_writes_nothing(argv, named, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the default --out, runs/<task>, would land here
    out = ["--out", str(tmp_path / "o")] if argv and argv[0] in TASKS else []
    assert main(argv + out) == 2
    assert named in one_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_bad_option_in_a_real_process_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "torch_pepper", "bukin", "--trials", "0", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("torch-pepper: ") and "--trials" in proc.stderr


@pytest.mark.parametrize("kind", ["tensorboard", "wandb"])
def test_missing_logger_package_names_the_extra(kind, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(loggers._PACKAGES, kind, "torch_pepper_no_such_package")
    assert main(["bukin", *TINY[:-1], kind, "--out", str(tmp_path / "o")]) == 2
    assert f"install torch-pepper[{kind}]" in one_line(capsys)
    assert not (tmp_path / "o").exists()


def test_out_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("keep")
    assert main(["bukin", *TINY, "--out", str(tmp_path / "f")]) == 2
    assert "is a file" in one_line(capsys)
    assert main(["bukin", *TINY, "--out", str(tmp_path / "f" / "sub")]) == 2
    assert "under the file" in one_line(capsys)
    assert (tmp_path / "f").read_text() == "keep" and list(tmp_path.iterdir()) == [tmp_path / "f"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod 0o500, so the folder is writable")
def test_out_is_not_writable(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert main(["bukin", *TINY, "--out", str(locked / "run")]) == 2
        assert "no permission" in one_line(capsys)
    finally:
        locked.chmod(0o700)
    assert list(locked.iterdir()) == []


def broken_folders(tmp_path, finished):
    """name -> a folder with no usable checkpoint (made on first use)."""
    good = (finished / "checkpoint.pt").read_bytes()
    made = {"missing": tmp_path / "missing", "empty folder": tmp_path / "empty"}
    made["empty folder"].mkdir()
    killed = tmp_path / "killed"  # killed while writing its first checkpoint: only temp files
    killed.mkdir()
    (killed / "checkpointk2j3h4.pt").write_bytes(good[: len(good) // 3])
    made["killed before a checkpoint"] = killed
    for name, data in (("garbage", b"not a checkpoint at all"), ("truncated", good[: len(good) // 2]),
                       ("empty checkpoint", b""), ("not a run's", None)):
        folder = tmp_path / name.replace(" ", "_")
        folder.mkdir()
        if data is None:
            torch.save([1, 2, 3], folder / "checkpoint.pt")
        else:
            (folder / "checkpoint.pt").write_bytes(data)
        made[name] = folder
    return made


def test_resume_without_a_usable_checkpoint_is_one_line(tmp_path, finished, capsys):
    for name, folder in broken_folders(tmp_path, finished).items():
        before = snapshot(folder) if folder.exists() else None
        assert main(["bukin", "--resume", str(folder), "--no-progress"]) == 2, name
        assert "start a new run" in one_line(capsys), name
        assert (snapshot(folder) if folder.exists() else None) == before, name


def test_resume_of_another_tasks_run_is_refused(finished, capsys):
    before = snapshot(finished)
    assert main(["arm", "--resume", str(finished), "--no-progress", "--logger", "none"]) == 2
    assert "holds a run of the bukin task" in one_line(capsys)
    assert snapshot(finished) == before


def test_resume_refuses_options_that_differ(finished, tmp_path, capsys):
    before = snapshot(finished)
    argv = ["bukin", "--resume", str(finished), "--no-progress", "--logger", "none"]
    assert main(argv + ["--trials", "3", "--temperature", "0.5"]) == 2
    err = one_line(capsys)
    assert "--trials 3 (the run's: 2)" in err and "--temperature 0.5 (the run's: 0.01)" in err
    assert main(argv + ["--out", str(tmp_path / "elsewhere")]) == 2
    assert "--out" in one_line(capsys)
    assert snapshot(finished) == before and not (tmp_path / "elsewhere").exists()


def test_resume_accepts_the_runs_own_options(finished, capsys):
    before = json.loads((finished / "results.json").read_text())
    assert main(["bukin", "--resume", str(finished), "--trials", "2", "--iterations", "3", "--algos", "pepper",
                 "--no-progress", "--logger", "none"]) == 0
    after = json.loads((finished / "results.json").read_text())
    assert capsys.readouterr().out == f"{results_table(after)}\nresults in {finished / 'results.json'}\n"
    assert after["algorithms"]["pepper"]["return_mean"] == before["algorithms"]["pepper"]["return_mean"]


def test_a_finished_arm_run_prints_its_table_then_where_its_results_are(tmp_path, capsys):
    out = tmp_path / "arm"
    assert main(["arm", "--algos", "pepper,cmaes", "--rollouts", "6", "--elites", "3", *TINY, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    table = (out / "table.md").read_text()
    assert table.startswith("| algorithm | it. 1 |") and "| pepper |" in table and "| cmaes |" in table
    assert printed == f"{table}\nresults in {out / 'results.json'}\n"


def test_a_failing_run_is_one_line_and_exit_1(tmp_path, monkeypatch, capsys):
    episode, calls = BukinEnv.episode, []

    def dying(self, theta):
        calls.append(1)
        if len(calls) == 4:  # the initial evaluation, then iteration 1's rollouts and evaluation
            raise RuntimeError("simulator died")
        return episode(self, theta)

    monkeypatch.setattr(BukinEnv, "episode", dying)
    out = tmp_path / "o"
    assert main(["bukin", *TINY, "--checkpoint-every", "0", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "results in" not in captured.out
    err = captured.err
    assert err.startswith("torch-pepper: the run failed: RuntimeError: simulator died") and err.count("\n") == 1
    assert f"--resume {out}" in err


def test_a_second_run_into_a_folder_in_use_is_one_line_and_exit_2(finished, capsys):
    from tests.helpers import another_run_holds

    with another_run_holds(finished) as pid:
        before = snapshot(finished)
        assert main(["bukin", *TINY, "--out", str(finished)]) == 2
        assert f"in use by the run of process {pid}" in one_line(capsys)
        assert main(["bukin", "--resume", str(finished), "--no-progress", "--logger", "none"]) == 2
        assert f"in use by the run of process {pid}" in one_line(capsys)
        assert snapshot(finished) == before


def test_a_failed_new_run_beside_a_finished_one_does_not_offer_to_resume_that_one(tmp_path, finished, monkeypatch,
                                                                                     capsys):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    for path in out.iterdir():  # the earlier run ended a minute ago
        os.utime(path, (path.stat().st_atime - 60, path.stat().st_mtime - 60))

    def dying(self, theta):  # at the first evaluation, before the new run's first checkpoint
        raise RuntimeError("simulator died")

    monkeypatch.setattr(BukinEnv, "episode", dying)
    assert main(["bukin", *TINY, "--checkpoint-every", "0", "--out", str(out)]) == 1
    err = one_line(capsys)
    assert "simulator died" in err and "--resume" not in err  # it would continue the finished run
    assert snapshot(out) == snapshot(finished)  # the finished run's record stays


def test_csv_logger_writes_every_tasks_metrics(tmp_path):
    assert main(["bukin", *TINY[:-1], "csv", "--out", str(tmp_path)]) == 0
    rows = (tmp_path / "bukin" / "scalars" / "pepper" / "return_mean.csv").read_text().splitlines()
    assert len(rows) == 4  # iterations 0..3


def test_csv_logger_makes_no_empty_folders(tmp_path):
    assert main(["bukin", *TINY[:-1], "csv", "--out", str(tmp_path)]) == 0
    assert [p.name for p in (tmp_path / "bukin").iterdir()] == ["scalars"]  # no videos/, no texts/


def test_tensorboard_logger(tmp_path):
    pytest.importorskip("tensorboard", reason="the [tensorboard] extra is not installed")
    assert main(["bukin", *TINY[:-1], "tensorboard", "--out", str(tmp_path)]) == 0
    assert list((tmp_path / "bukin").glob("events.out.tfevents.*"))


def test_a_setting_the_library_refuses_is_one_line_too(tmp_path, capsys, monkeypatch):
    """RunConfig's own checks stand behind the parser's: their ValueError is one line, exit 2."""
    from torch_pepper.experiment import RunConfig

    def refuse(self):
        raise ValueError("trials must be >= 1\n  (a refused setting)")

    monkeypatch.setattr(RunConfig, "check", refuse)
    out = tmp_path / "run"
    assert main(["bukin", "--trials", "1", "--iterations", "1", "--no-progress", "--out", str(out)]) == 2
    assert "trials must be >= 1 (a refused setting)" in one_line(capsys)
    assert not out.exists()
