"""Runs on a Ray cluster of two nodes: ``run_task(cluster=...)`` gives the results of the local
pool for the same split, a killed worker's unit runs again with nothing lost, and a run
started locally resumes on the cluster; NAO's episodes on Ray actors (``NaoRayPool``) and
``train``'s rollouts on them are the local ones, also after an actor died."""

import json
import os
from functools import partial
from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")

from ray.cluster_utils import Cluster  # noqa: E402

from tests.helpers import strip_seconds  # noqa: E402
from torch_pepper import train  # noqa: E402
from torch_pepper.envs import GymFactory  # noqa: E402
from torch_pepper.rollouts.nao import NaoRolloutPool  # noqa: E402
from torch_pepper.rollouts.nao import NaoRayPool  # noqa: E402
from torch_pepper.experiment import RunConfig, run_task  # noqa: E402
from torch_pepper.tasks.arm import FinalMeans, make_task  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ray_cluster():
    """A Ray cluster of two nodes with one CPU each, on this machine, this process connected
    to it (the tests pass ``"auto"`` to join it); shut down after this module's tests, so
    that its processes leave the rest of the suite alone."""
    # a loaded host starts a node slowly: Ray's default wait for its registration is 30 s
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "120")
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    # the workers import the tests' own hooks as pytest's process does: the repository on their path
    root = Path(__file__).resolve().parents[2]
    path = os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    ray.init(address=nodes.address, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        yield "auto"
    finally:
        ray.shutdown()
        nodes.shutdown()


def config(**kw):
    return RunConfig(**dict(dict(algos=["pepper", "cmaes"], trials=3, iterations=6, rollouts=8, elites=4, latent_dim=2,
                                 init_variance=0.01, checkpoint_every=0.0), **kw))


def without_seconds(results: dict) -> dict:
    return {**results, "algorithms": {a: {k: v for k, v in e.items() if k != "seconds"}
                                      for a, e in results["algorithms"].items()}}


class Stop(FinalMeans):
    """At ``algo``'s iteration ``at``, once (a file marks it): ``how="raise"`` raises, as a
    simulator error would; ``how="kill"`` ends the worker process at once, as a lost node does."""

    def __init__(self, iterations, trials, algo, at, marker, how):
        super().__init__(iterations, trials)
        self.algo, self.at, self.marker, self.how = algo, at, Path(marker), how

    def __call__(self, algo, iteration, search, td):
        super().__call__(algo, iteration, search, td)
        if algo == self.algo and iteration == self.at and not self.marker.exists():
            self.marker.touch()
            if self.how == "kill":
                os._exit(1)
            raise RuntimeError("simulator died")


def run(out, cfg, hook, **where):
    build = partial(make_task, num_joints=5, on_iteration=hook)
    return run_task(build(), cfg, out, progress=False, make_task=build, **where)


def test_the_cluster_gives_the_local_pools_results(tmp_path, ray_cluster):
    cfg = config()
    here, there = FinalMeans(cfg.iterations, cfg.trials), FinalMeans(cfg.iterations, cfg.trials)
    local = run(tmp_path / "local", cfg, here, workers=2)
    remote = run(tmp_path / "ray", cfg, there, cluster=ray_cluster)
    assert without_seconds(remote) == without_seconds(local)
    for algo in cfg.algos:  # the hook's state came back from the Ray workers too
        assert torch.equal(there.means[algo], here.means[algo])
    assert not list((tmp_path / "ray").glob("checkpoint.*.pt"))


def test_a_killed_worker_loses_nothing(tmp_path, ray_cluster):
    cfg = config()
    local = run(tmp_path / "local", cfg, FinalMeans(cfg.iterations, cfg.trials), workers=2)
    hook = Stop(cfg.iterations, cfg.trials, "cmaes", 4, tmp_path / "killed", "kill")
    with pytest.warns(RuntimeWarning, match=r"worker running \('cmaes', \(\d, \d\)\) died; Ray runs it again"):
        remote = run(tmp_path / "ray", cfg, hook, cluster=ray_cluster)
    assert hook.marker.exists()
    assert without_seconds(remote) == without_seconds(local)


def test_a_run_started_locally_resumes_on_the_cluster(tmp_path, ray_cluster):
    cfg = config()
    full = run(tmp_path / "full", cfg, FinalMeans(cfg.iterations, cfg.trials), workers=1)
    hook = Stop(cfg.iterations, cfg.trials, "cmaes", 3, tmp_path / "died", "raise")
    with pytest.raises(RuntimeError, match="simulator died"):
        run(tmp_path / "cut", cfg, hook, workers=2)
    assert json.loads((tmp_path / "cut" / "results.json").read_text())["error"] == "RuntimeError: simulator died"
    resumed = run(tmp_path / "cut", cfg, hook, cluster=ray_cluster, resume=True)
    assert without_seconds(resumed) == without_seconds(full)


def test_a_cluster_that_is_not_one_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="ray://HOST:PORT"):
        run(tmp_path / "x", config(), None, cluster="slurm")
    assert not (tmp_path / "x").exists()


def test_ray_actors_play_the_local_pools_episodes_and_replace_a_dead_one(ray_cluster):
    g = torch.Generator().manual_seed(0)
    draws = [0.1 * torch.randn(6, 26, 2, generator=g) for _ in range(3)] + [torch.zeros(1, 26, 2)]
    with NaoRolloutPool(2) as local:
        expected = [local.episode(theta) for theta in draws]
    pool = NaoRayPool(ray_cluster, 2)
    try:
        played = [pool.episode(draws[0]), pool.episode(draws[1])]
        pool.kill_actor(0)
        with pytest.warns(RuntimeWarning, match=r"actor 0 died while simulating episode \d of 6; a fresh actor runs it again"):
            played.append(pool.episode(draws[2]))
        played.append(pool.episode(draws[3]))  # a smaller call: the mean policy's evaluation
    finally:
        pool.close()
    for want, got in zip(expected, played):
        assert got.batch_size == want.batch_size
        assert set(got.keys(True, True)) == set(want.keys(True, True))
        for key in want.keys(True, True):
            assert torch.equal(got[key], want[key]), key


class DyingGym(GymFactory):
    """``GymFactory(env_id)`` whose copies of ``num_envs`` rows end their process at their
    ``at``-th reset, once (a file marks it), as a lost node does."""

    def __init__(self, env_id, num_envs, at, marker):
        super().__init__(env_id)
        self.rows, self.at, self.marker = num_envs, at, str(marker)

    def __call__(self, num_envs: int = 1):
        from torchrl.envs import Transform, TransformedEnv

        env = super().__call__(num_envs)
        if num_envs != self.rows:
            return env
        marker, at = Path(self.marker), self.at

        class Die(Transform):
            resets = 0

            def _reset(self, tensordict, tensordict_reset):
                Die.resets += 1
                if Die.resets == at and not marker.exists():
                    marker.touch()
                    os._exit(1)
                return tensordict_reset

        return TransformedEnv(env, Die())


def test_trains_rollouts_on_ray_actors_are_the_local_ones_also_after_an_actor_died(tmp_path, ray_cluster):
    pytest.importorskip("gymnasium")
    kw = dict(algorithm="pepper-adaptive", iterations=3, rollouts=4, trials=2, progress=False)
    local = strip_seconds(train(GymFactory("Pendulum-v1"), **kw))
    assert strip_seconds(train(GymFactory("Pendulum-v1"), cluster=ray_cluster, **kw)) == local  # 2 actors
    dying = DyingGym("Pendulum-v1", 4, 2, tmp_path / "died")  # an actor's 4 rows, its second pass
    with pytest.warns(RuntimeWarning, match=r"train actor \d died while playing rollouts [04]-[37] of 8; a fresh"):
        remote = train(dying, cluster=ray_cluster, **kw)
    assert (tmp_path / "died").exists() and strip_seconds(remote) == local
