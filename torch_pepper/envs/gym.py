"""Gymnasium envs for :func:`torch_pepper.train`, stepped in this process."""

from __future__ import annotations

import contextlib
import logging
import warnings
from typing import Any

from torchrl.envs import EnvBase

from .errors import EnvSetupError

__all__ = ["GymFactory", "mujoco_warnings_as_python_warnings"]


class GymFactory:
    """``make_env`` for :func:`torch_pepper.train`: ``factory(num_envs=n)`` is torchrl's
    ``GymWrapper`` over Gymnasium's synchronous vector env of ``n`` copies of ``env_id``.

    Synchronous, in this process: MuJoCo steps take tens of microseconds, so the worker
    processes of torchrl's ``GymEnv(..., num_envs=n)`` (Gymnasium's ``AsyncVectorEnv``, one
    process per copy) would spend more on inter-process traffic than on physics, and a small
    machine cannot run hundreds of them. The vector env resets a finished copy in the same
    step (``AutoresetMode.SAME_STEP``, the mode torchrl's wrapper takes). While the copies
    are built, MuJoCo's model-compiler warnings (which its C library prints on stderr and
    appends to a ``MUJOCO_LOG.TXT`` in the working folder, once per copy) become Python
    warnings, shown once, and torchrl's INFO lines on the info entries' specs are left out.
    Picklable (``SerialEnv``/``ParallelEnv`` workers can call it).

    Args:
        env_id: a Gymnasium id, e.g. ``"HalfCheetah-v5"`` (MuJoCo ones need the ``[gym]`` extra),
            or ``"module:ID"`` for an env that ``module`` registers when imported.
        **make_kwargs: passed to ``gymnasium.make_vec`` (e.g. ``render_mode``).
    """

    def __init__(self, env_id: str, **make_kwargs: Any) -> None:
        self.env_id, self.make_kwargs = str(env_id), dict(make_kwargs)

    def __call__(self, num_envs: int = 1) -> EnvBase:
        try:
            import gymnasium as gym
        except ModuleNotFoundError as exc:
            raise ModuleNotFoundError("Gymnasium envs need gymnasium: pip install -e \".[gym]\" "
                                      "(gymnasium with MuJoCo)") from exc
        from torchrl.envs import GymWrapper

        try:
            with mujoco_warnings_as_python_warnings():
                env = gym.make_vec(self.env_id, num_envs=num_envs, vectorization_mode="sync",
                                   vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
                                   **self.make_kwargs)
        except gym.error.Error as exc:  # an unknown id, a missing dependency (e.g. mujoco)
            hint = ""
            if isinstance(exc, (gym.error.NamespaceNotFound, gym.error.NameNotFound)) and ":" not in self.env_id:
                hint = (f" If a package registers the env when it is imported, give MODULE:{self.env_id}: "
                        "Gymnasium imports MODULE first.")
            raise EnvSetupError(f"Gymnasium cannot make {self.env_id!r}: {str(exc).rstrip()}{hint}") from exc
        # torchrl logs at INFO how it finds the specs of Gymnasium's info entries (a dummy step)
        torchrl_log = logging.getLogger("torchrl")
        level = torchrl_log.level
        torchrl_log.setLevel(max(level, logging.WARNING))
        try:
            return GymWrapper(env)
        finally:
            torchrl_log.setLevel(level)

    def __repr__(self) -> str:
        return f"GymFactory({self.env_id!r})"


@contextlib.contextmanager
def mujoco_warnings_as_python_warnings():
    """MuJoCo's warnings as ``RuntimeWarning`` inside the block (no-op without mujoco)."""
    try:
        import mujoco
    except ModuleNotFoundError:
        yield
        return
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2))
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
