"""CMA-ES from the ``cma`` package (pycma) in the same ask/tell form as the EM searches."""

from __future__ import annotations

import io
import pickle

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from .base import NoOptions, PeerSearch, SearchSettings, checked_returns

__all__ = ["CMAESSearch", "build_cmaes"]

_NUMPY_GLOBAL = "numpy.random global RandomState"


class _Pickler(pickle.Pickler):
    """Pickles numpy's global RandomState as a reference, not as a copy of its state."""

    def persistent_id(self, obj):
        return _NUMPY_GLOBAL if obj is np.random.randn.__self__ else None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid != _NUMPY_GLOBAL:
            raise pickle.UnpicklingError(f"unknown reference {pid!r} in a CMA-ES state")
        return np.random.randn.__self__


class CMAESSearch(PeerSearch):
    """CMA-ES from the ``cma`` package (pycma), one ``CMAEvolutionStrategy`` per learner.

    It searches ``vec(Theta)`` (``d p`` dims) with ``x0 = vec(M0)``, ``sigma0 = sqrt(s0)``,
    ``popsize = H``, ``CMA_mu = k`` and every stopping tolerance off, so it runs all
    iterations; fitness = minus the rollout's return. Nothing of CMA-ES is re-implemented.

    Args:
        mean0: ``(*B, d, p)`` initial means.
        init_variance: ``s0`` per parameter (positive, finite).
        rollouts: ``H`` (popsize). elites: ``k`` (``CMA_mu``); None: pycma's own default,
            ``H // 2``.
        seed: learner ``b`` uses seed ``seed + b`` and its own random stream, so a learner's
            run does not depend on the others (``b`` of a batch seeded ``s`` is the single
            learner seeded ``s + b``; a run's trials can be split between processes).
        diagonal: separable CMA-ES (``sep-cmaes``; Ros & Hansen 2008): pycma's
            ``CMA_diagonal=True``, a diagonal covariance learnt at a rate ~``d p`` times
            faster than the full one's.

    Random numbers: pycma draws from numpy's global generator through two paths, the
    ``randn`` its sampler and options hold (a bound method of the global ``RandomState``,
    kept from construction) and direct ``np.random`` calls (from 300 dims on, its default
    step-size rule TPA draws ``np.random.randint`` in every ``tell``). Each learner keeps
    its own state of that generator (seeded ``seed + b`` by pycma itself), swapped in around
    its ``ask`` and ``tell``, and the caller's global state is restored afterwards: learners
    do not share a stream, and nothing outside sees pycma draw. :meth:`state_dict` pickles
    the strategies with the global generator as a reference, plus the learners' states: a
    plain pickle would give the unpickled samplers a private copy of the generator, the two
    paths would then draw from two streams, and a resumed run would leave the uninterrupted
    one at the first ``tell`` after the resume.

    pycma's eigendecompositions run on numpy's BLAS: on a small, busy machine limit its
    threads (``threadpoolctl.threadpool_limits(1)``, as the command line does).
    """

    label = "CMA-ES"
    variance_meaning = " (its step size is sqrt(s0))"

    def __init__(self, mean0: Tensor, *, init_variance: float, rollouts: int, elites: int | None = None,
                 seed: int = 0, diagonal: bool = False) -> None:
        import cma

        super().__init__(mean0, init_variance=init_variance, rollouts=rollouts, elites=elites, seed=seed)
        flat = mean0.reshape(-1, mean0.shape[-2] * mean0.shape[-1]).double().cpu().numpy()
        opts = {
            "popsize": rollouts,
            "CMA_mu": self.elites_or(max(1, rollouts // 2)),
            "verbose": -9,
            "maxiter": float("inf"),
            "maxfevals": float("inf"),
            "tolfun": 0,
            "tolfunhist": 0,
            "tolfunrel": 0,
            "tolx": 0,
            "tolstagnation": float("inf"),
            "tolflatfitness": float("inf"),
            "tolconditioncov": float("inf"),
            "tolupsigma": float("inf"),
            "tolstdupsigma": float("inf"),  # cma's stdupsigma check, if present
        }
        if diagonal:  # separable CMA-ES (Ros & Hansen 2008): pycma's diagonal covariance, all along
            opts["CMA_diagonal"] = True
        known = cma.CMAOptions()
        opts = {k: v for k, v in opts.items() if k in known}
        caller = np.random.get_state()
        self.es, self.streams = [], []
        for b, x in enumerate(flat):
            # what pycma's seed option does (np.random.seed), except that pycma takes seed 0
            # for "from the clock": seeded here, seed + b = 0 is as repeatable as any other
            np.random.seed(self.seed + b)
            self.es.append(cma.CMAEvolutionStrategy(x, float(np.sqrt(init_variance)), dict(opts, seed=float("nan"))))
            self.streams.append(np.random.get_state())
        np.random.set_state(caller)

    def _each(self, call) -> list:
        """``call(b, es)`` for every learner, each on its own state of numpy's global generator."""
        caller, out = np.random.get_state(), []
        try:
            for b, es in enumerate(self.es):
                np.random.set_state(self.streams[b])
                out.append(call(b, es))
                self.streams[b] = np.random.get_state()
        finally:
            np.random.set_state(caller)
        return out

    def _sample(self) -> tuple[Tensor, list]:
        """The rollouts and each learner's solutions, ``(H, d p)`` arrays."""
        asked = self._each(lambda b, es: np.asarray(es.ask()))
        sols = torch.as_tensor(np.stack(asked), dtype=self.dtype, device=self.device)
        return sols.reshape(*self.batch_shape, self.rollouts, *self.shape[-2:]), asked

    def _update(self, td: TensorDictBase, asked: list) -> None:
        returns = checked_returns(td, (len(self.es),), self.rollouts, torch.float64).cpu().numpy()
        self._each(lambda b, es: es.tell(list(asked[b]), list(-returns[b])))

    @property
    def mean(self) -> Tensor:
        m = np.stack([es.mean for es in self.es])
        return torch.as_tensor(m, dtype=self.dtype, device=self.device).reshape(self.shape)

    @property
    def principal_direction(self) -> Tensor | None:
        """``(*B, d)``: the top eigenvector of each learner's covariance when ``p = 1`` (the
        search space is then the action space), else None."""
        if self.shape[-1] != 1:
            return None
        vecs = [torch.linalg.eigh(torch.as_tensor(_covariance(es))).eigenvectors[:, -1] for es in self.es]
        return torch.stack(vecs).to(self.dtype).reshape(*self.shape[:-1])

    def state_dict(self) -> dict:
        buf = io.BytesIO()
        _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(self.es)
        return {"es": buf.getvalue(), "streams": list(self.streams)}

    def load_state_dict(self, state: dict) -> None:
        if "streams" not in state:  # saved before each learner had its own stream
            raise ValueError("this CMA-ES checkpoint is from an older torch_pepper, whose learners shared one "
                             "random stream: it cannot continue exactly; start a new run")
        self.es = _Unpickler(io.BytesIO(state["es"])).load()
        self.streams = list(state["streams"])
        self._pending = None


def _covariance(es) -> np.ndarray:
    """The strategy's covariance shape: its full matrix, or, for separable CMA-ES (whose
    sampler keeps none), the diagonal of its per-coordinate scaling."""
    C = es.sm.covariance_matrix
    if C is not None:
        return C
    return np.diag(np.broadcast_to(np.asarray(es.sigma_vec.scaling, dtype=float), (es.N,)) ** 2)


def build_cmaes(s: SearchSettings, o: NoOptions, *, diagonal: bool = False) -> CMAESSearch:
    """CMA-ES (pycma; ``diagonal``: sep-CMA-ES), ``elites`` its ``CMA_mu`` (None: pycma's own
    default, ``popsize // 2``)."""
    return CMAESSearch(s.initial_mean(), init_variance=s.init_variance, rollouts=s.rollouts, elites=s.elites,
                       seed=s.seed, diagonal=diagonal)
