"""SNES and PGPE from evotorch (the ``[peers]`` extra): the adapters follow evotorch's own
``SNES`` and ``PGPE`` searchers, run by their own ``step()`` on the same objective from the
same seed (so the adapters pass the samples, the returns' sign and order and the ``d x p``
reshape as evotorch expects, with its recommended settings); PGPE's antithetic pairs; the
checks; a checkpoint round trip; and, with evotorch hidden, the one-line install hint from
the registry, the command line and ``train``."""

import io
import logging
import math
import sys
from importlib.util import find_spec

import pytest
import torch
from tensordict import TensorDict

from torch_pepper.cli import main
from torch_pepper.cli.parser import UsageError, _check_algos
from torch_pepper.names import ALGORITHMS, OPTIONAL, PAIRED, PEERS, installed, missing_extra
from torch_pepper.search import make_search

torch.set_num_threads(1)

needs_evotorch = pytest.mark.skipif(find_spec("evotorch") is None, reason="needs the [peers] extra (evotorch)")

HINT = "needs evotorch: pip install -e '.[peers]'"
B, D, P, H, S0 = 2, 3, 2, 10, 0.5


def quadratic_td(theta, target):
    """One-step episodes with return -|theta - target|^2 (theta ``(*B, H, d, p)``)."""
    r = -((theta - target) ** 2).sum((-1, -2))
    return TensorDict({("next", "reward"): r[..., None, None]}, batch_size=[*r.shape, 1])


def problem_case(seed=0):
    """Targets and initial means per learner, ``(B, d, p)``, float64."""
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, D, P, generator=g, dtype=torch.float64) * 2,
            torch.randn(B, D, P, generator=g, dtype=torch.float64) * 0.3)


def evotorch_searchers(cls, targets, mean0, seed, **options):
    """One evotorch searcher per learner on its own ``Problem`` (seeded ``seed + b``, as the
    adapters seed learner ``b``), maximising the same quadratic of the ``d x p`` matrix."""
    from evotorch import Problem

    logging.getLogger("evotorch").setLevel(logging.WARNING)
    searchers = []
    for b in range(B):
        def f(x, target=targets[b]):
            return -((x.reshape(-1, D, P) - target) ** 2).sum((-1, -2))

        problem = Problem("max", f, solution_length=D * P, vectorized=True, dtype=torch.float64, seed=seed + b,
                          initial_bounds=(-1.0, 1.0))
        searchers.append(cls(problem, popsize=H, center_init=mean0[b].reshape(-1), **options))
    return searchers


def follow(search, searchers, targets, iterations):
    """Run the adapter and evotorch's searchers side by side; returns the adapter's and the
    searchers' centres and standard deviations after ``iterations`` updates, ``(B, d, p)``."""
    for s in searchers:
        s.step()  # evotorch's first step samples and evaluates the first population
    for _ in range(iterations):
        theta = search.ask()
        pops = torch.stack([s.population.values for s in searchers]).reshape(B, H, D, P)
        assert torch.allclose(theta, pops, rtol=0, atol=1e-12)  # the same rollouts, in the same order
        search.tell(quadratic_td(theta, targets[:, None]))
        for s in searchers:
            s.step()  # the update from those rollouts' fitnesses, then the next population
    mu = torch.stack([s.status["center"] for s in searchers]).reshape(B, D, P)
    sigma = torch.stack([s.status["stdev"] for s in searchers]).reshape(B, D, P)
    return search.mean, search.stdev, mu, sigma


def settings(**kw):
    return dict(dict(action_dim=D, feature_dim=P, batch_shape=(B,), rollouts=H, elites=None, init_variance=S0,
                     seed=5, dtype=torch.float64), **kw)


@needs_evotorch
def test_snes_follows_evotorchs_snes_searcher_exactly():
    from evotorch.algorithms import SNES

    targets, mean0 = problem_case()
    search = make_search("snes", **settings(mean0=mean0))
    # SNES's own defaults: learning rates from the dimension (Schaul et al. 2011), "nes" ranking
    searchers = evotorch_searchers(SNES, targets, mean0, seed=5, stdev_init=math.sqrt(S0))
    mean, stdev, mu, sigma = follow(search, searchers, targets, iterations=6)
    assert torch.equal(mean, mu) and torch.equal(stdev, sigma)
    assert not torch.allclose(mean, mean0, atol=1e-3)  # it moved
    assert ((mean - targets) ** 2).sum() < ((mean0 - targets) ** 2).sum()  # towards the targets: maximised


@needs_evotorch
def test_pgpe_follows_evotorchs_pgpe_searcher_with_its_recommended_clipup_settings():
    from evotorch.algorithms import PGPE

    targets, mean0 = problem_case(1)
    search = make_search("pgpe", **settings(mean0=mean0))
    # evotorch's gym example: radius_init, max_speed = radius_init / 15, step = max_speed / 2,
    # stdev learning rate 0.1, ClipUp with momentum 0.9; the radius of sqrt(s0) per parameter
    radius = math.sqrt(D * P * S0)
    searchers = evotorch_searchers(PGPE, targets, mean0, seed=5, radius_init=radius,
                                   center_learning_rate=radius / 15 / 2, stdev_learning_rate=0.1,
                                   optimizer="clipup", optimizer_config={"max_speed": radius / 15, "momentum": 0.9})
    assert torch.allclose(searchers[0].status["stdev"], torch.full((D * P,), math.sqrt(S0), dtype=torch.float64))
    mean, stdev, mu, sigma = follow(search, searchers, targets, iterations=6)
    # the searcher's ClipUp object and the functional one round differently (1e-16)
    assert torch.allclose(mean, mu, rtol=0, atol=1e-12) and torch.allclose(stdev, sigma, rtol=0, atol=1e-12)
    assert not torch.allclose(stdev, torch.full_like(stdev, math.sqrt(S0)), atol=1e-3)  # sigma was learnt
    assert ((mean - targets) ** 2).sum() < ((mean0 - targets) ** 2).sum()


@needs_evotorch
def test_pgpe_draws_antithetic_pairs_and_needs_an_even_population():
    s = make_search("pgpe", **settings())
    theta = s.ask()
    e = theta - s.mean[:, None]
    assert torch.equal(e[:, 1::2], -e[:, 0::2]) and (e[:, 0::2].abs() > 0).all()
    with pytest.raises(ValueError, match="rollouts H must be even, got 9"):
        make_search("pgpe", **settings(rollouts=9))


@needs_evotorch
@pytest.mark.parametrize("name", ["snes", "pgpe"])
def test_shapes_dtype_and_the_checks(name):
    s = make_search(name, **settings(batch_shape=(2, 3), dtype=torch.float32))
    theta = s.ask()
    assert theta.shape == (2, 3, H, D, P) and theta.dtype == torch.float32
    assert s.mean.shape == (2, 3, D, P) and s.mean.dtype == torch.float32 and torch.equal(s.mean, torch.zeros(2, 3, D, P))
    assert torch.allclose(theta.std(-3).mean(), torch.tensor(math.sqrt(S0)), rtol=0.2)  # sqrt(s0) per parameter
    assert s.latent_dims is None and s.principal_direction is None
    bad = quadratic_td(theta, torch.zeros(D, P))
    bad[("next", "reward")][0, 1, 4] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        s.tell(bad)
    s.tell(quadratic_td(theta, torch.ones(D, P)))
    with pytest.raises(RuntimeError, match="without a matching ask"):
        s.tell(quadratic_td(theta, torch.ones(D, P)))
    from torch_pepper.search.nes import SNESSearch
    from torch_pepper.search.pgpe import PGPESearch

    cls = SNESSearch if name == "snes" else PGPESearch
    with pytest.raises(ValueError, match="positive finite initial variance"):
        cls(torch.zeros(2, D, P), init_variance=float("inf"), rollouts=H)
    with pytest.raises(ValueError, match="at least 2 rollouts"):
        cls(torch.zeros(2, D, P), init_variance=S0, rollouts=0)


@needs_evotorch
@pytest.mark.parametrize("name", ["snes", "pgpe"])
def test_a_saved_checkpoint_resumes_exactly_and_elites_change_nothing(name):
    target = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=torch.float64)

    def run(search, n):
        for _ in range(n):
            search.tell(quadratic_td(search.ask(), target))
        return search

    full = run(make_search(name, **settings()), 8)
    buf = io.BytesIO()
    torch.save(run(make_search(name, **settings()), 3).state_dict(), buf)  # as a checkpoint holds it
    resumed = make_search(name, **settings())
    resumed.ask()  # a draw that the checkpoint's generator states undo
    resumed.load_state_dict(torch.load(io.BytesIO(buf.getvalue()), weights_only=False))
    assert torch.equal(run(resumed, 5).mean, full.mean)
    assert torch.equal(run(make_search(name, **settings(elites=3)), 8).mean, full.mean)  # ranks weigh all H
    assert not torch.equal(run(make_search(name, **settings(seed=6)), 8).mean, full.mean)


@pytest.fixture
def no_evotorch(monkeypatch):
    """evotorch as if not installed (importing it fails, find_spec finds nothing)."""
    monkeypatch.setitem(sys.modules, "evotorch", None)
    for module in ("nes", "pgpe", "evotorch_adapter"):
        monkeypatch.delitem(sys.modules, f"torch_pepper.search.{module}", raising=False)


def test_without_evotorch_the_builders_say_what_to_install(no_evotorch):
    assert OPTIONAL == {"snes": "evotorch", "pgpe": "evotorch"}
    for name in ("snes", "pgpe"):
        with pytest.raises(ModuleNotFoundError) as err:
            make_search(name, **settings())
        assert str(err.value) == f"{name} {HINT}"
    assert missing_extra(["pepper", "snes", "pgpe"]) == "snes and pgpe need evotorch: pip install -e '.[peers]'"
    assert missing_extra(["pepper", "pibb"]) is None
    make_search("pibb", **settings())  # the others are untouched


def test_without_evotorch_all_and_peers_list_the_installed_ones(no_evotorch):
    assert _check_algos("all") == [a for a in ALGORITHMS if a not in ("snes", "pgpe")]
    assert _check_algos("peers") == [a for a in PEERS if a not in ("snes", "pgpe")]
    assert "snes" in ALGORITHMS and "pgpe" in PEERS and installed(["snes", "cmaes"]) == ["cmaes"]
    with pytest.raises(UsageError) as err:
        _check_algos("pepper,pgpe")
    assert str(err.value) == f"pgpe {HINT}"


def test_without_evotorch_the_command_line_and_train_refuse_in_one_line(no_evotorch, capsys, tmp_path):
    from torch_pepper import train

    assert main(["bukin", "--algos", "snes", "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == f"torch-pepper: snes {HINT}\n"
    assert not (tmp_path / "run").exists()

    def make_env():
        raise AssertionError("train built an env before refusing the algorithm")

    with pytest.raises(ValueError) as exc:
        train(make_env, ["pepper", "pgpe"], iterations=1, rollouts=4, elites=2)
    assert str(exc.value) == f"pgpe {HINT}"


@needs_evotorch
def test_with_evotorch_all_lists_them():
    assert installed(["snes", "pgpe"]) == ["snes", "pgpe"] and missing_extra(["snes", "pgpe"]) is None
    assert {"snes", "pgpe"} <= set(_check_algos("all")) and {"snes", "pgpe"} <= set(_check_algos("peers"))


def test_resuming_a_run_of_snes_without_evotorch_is_one_line(no_evotorch, capsys, tmp_path):
    from torch_pepper.experiment import RunConfig

    with pytest.raises(ValueError) as exc:
        RunConfig(algos=["pepper", "snes"], trials=1, iterations=1, rollouts=4, elites=2, latent_dim=1,
                  init_variance=0.1)
    assert str(exc.value) == f"snes {HINT}"
    from dataclasses import asdict

    config = asdict(RunConfig(algos=["pepper"], trials=1, iterations=1, rollouts=4, elites=2, latent_dim=1,
                              init_variance=0.1))
    checkpoint = {"task": "bukin", "config": dict(config, algos=["snes"]), "current": None,
                  "results": {"task": "bukin", "algorithms": {}}}
    (tmp_path / "run").mkdir()
    torch.save(checkpoint, tmp_path / "run" / "checkpoint.pt")
    assert main(["bukin", "--resume", str(tmp_path / "run"), "--no-progress"]) == 2
    assert capsys.readouterr().err == f"torch-pepper: snes {HINT}\n"


@pytest.mark.parametrize("algo", PAIRED)
def test_paired_algorithms_refuse_an_odd_number_of_rollouts_in_one_line(algo, capsys, tmp_path):
    assert main(["bukin", "--algos", f"pepper,{algo}", "--rollouts", "7", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{algo} draws antithetic pairs" in err and "even number of rollouts" in err
    assert not (tmp_path / "r").exists()
