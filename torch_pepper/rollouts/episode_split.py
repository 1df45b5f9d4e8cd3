"""Episodes in collected batches: one episode per row, as the EM losses take them.

A torchrl collector with ``reset_at_each_iter=True`` and ``frames_per_batch`` = the env's
batch numel x ``T`` gives rows ``[*B, H, T]`` that each start an episode; an episode that
ends early is followed by an auto-reset remainder, which the losses mask (every step after
the row's first ``("next", "done")``). A longer batch ``[*B, N, L]`` (rows of several
episodes each, or an env whose episodes end early more than once per row) is cut into one
episode per row by :func:`split_episodes`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from ..functional.rewards import check_episode_starts

__all__ = ["split_episodes"]


def _next_at_or_after(flag: Tensor) -> Tensor:
    """``(*S, L)`` bool -> for every step the first step ``>= t`` where ``flag`` is True (``L`` if none)."""
    L = flag.shape[-1]
    pos = torch.arange(L, device=flag.device).expand_as(flag)
    at = torch.where(flag, pos, torch.full_like(pos, L))
    return at.flip(-1).cummin(-1).values.flip(-1)


def _flat_flags(td: TensorDictBase, nb: int, is_init_key: NestedKey, done_key: NestedKey
                ) -> tuple[TensorDictBase, Tensor, Tensor]:
    """``td`` with its learners flattened ``[nl, N, L]``, and its checked ``is_init`` and
    ``done`` flags ``(nl, N, L)``."""
    if nb < 0 or td.batch_dims != nb + 2:
        raise ValueError(f"split_episodes takes a batch [*B, N, L] (rows, time); got batch size {tuple(td.batch_size)}")
    keys = td.keys(include_nested=True)
    for key in (is_init_key, done_key):
        if key not in keys:
            raise KeyError(f"split_episodes needs {key!r} in the batch (add torchrl's InitTracker "
                           "to the env: torch_pepper.envs.episodic_exploration does)")
    N, L = td.batch_size[nb:]
    nl = int(torch.Size(td.batch_size[:nb]).numel())
    flat = td.reshape(nl, N, L)
    is_init = flat.get(is_init_key).reshape(nl, N, L).to(torch.bool)
    done = flat.get(done_key).reshape(nl, N, L).to(torch.bool)
    check_episode_starts(is_init, is_init_key)
    return flat, is_init, done


def split_episodes(
    td: TensorDictBase,
    *,
    batch_dims: int | None = None,
    is_init_key: NestedKey = "is_init",
    done_key: NestedKey = ("next", "done"),
    mask_key: NestedKey = "mask",
) -> TensorDictBase:
    """Cut rows of consecutive episodes into one whole episode per row.

    ``td``: ``[*B, N, L]`` (learners, rows, time), with ``is_init_key`` (True on each
    episode's first step, torchrl's ``InitTracker``) and ``done_key``. An episode runs from
    an ``is_init`` step to the step before the next one. It is complete if it ends in
    ``done``, or if it is its row's only episode (the row length is then the horizon);
    the incomplete last episode of a row (cut by the batch's end) is dropped.

    Returns ``[*B, H', T']``: ``H'`` = the smallest number of complete episodes of any
    learner (each learner keeps its first ``H'``, in the order they started: by start step,
    then row), ``T'`` = the longest of the kept episodes. Step ``s`` of an episode is the
    input's step ``t0 + s``; the steps beyond an episode's end are padding: ``mask_key``
    False and ``done_key`` True there (the other entries repeat the episode's last step,
    finite), ``mask_key`` True on every real step (and'ed with the input's mask, if any),
    ``is_init_key`` True on step 0 only. The EM losses take the result as it is.

    Args:
        td: the batch; every row must start an episode (ValueError otherwise).
        batch_dims: how many leading dims are learners ``*B`` (default: all but the last two).

    >>> from tensordict import TensorDict
    >>> done = torch.tensor([[False, True, False, False, True, False]])  # episodes of 2, 3, 1+ steps
    >>> init = torch.tensor([[True, False, True, False, False, True]])
    >>> td = TensorDict({"is_init": init, ("next", "done"): done, "x": torch.arange(6.0)[None]}, [1, 6])
    >>> out = split_episodes(td)
    >>> out.batch_size, out["x"], out["mask"]
    (torch.Size([2, 3]), tensor([[0., 1., 1.],
            [2., 3., 4.]]), tensor([[ True,  True, False],
            [ True,  True,  True]]))
    """
    nb = td.batch_dims - 2 if batch_dims is None else int(batch_dims)
    flat, is_init, done = _flat_flags(td, nb, is_init_key, done_key)
    B, (nl, N, L) = td.batch_size[:nb], is_init.shape

    # every episode: (learner, row, first step), in torch.nonzero's row-major order
    b, n, t0 = is_init.nonzero(as_tuple=True)
    starts = _next_at_or_after(is_init)  # (nl, N, L)
    next_start = torch.cat([starts[..., 1:], torch.full_like(starts[..., :1], L)], -1)  # the first start after t
    end = next_start[b, n, t0]  # exclusive end of each episode's steps: (E,)
    first_done = _next_at_or_after(done)[b, n, t0]  # (E,)
    ended = first_done < end
    only = is_init.sum(-1)[b, n] == 1  # the row's only episode: the row length is its horizon
    complete = ended | only
    length = torch.where(ended, first_done - t0 + 1, end - t0)

    # keep each learner's first H' complete episodes, by start step then row
    b, n, t0, length = b[complete], n[complete], t0[complete], length[complete]
    counts = torch.bincount(b, minlength=nl)
    H = int(counts.min())
    if H == 0:
        raise ValueError(
            "a learner of the batch has no complete episode (each ended by done, or the only one "
            "of its row): collect longer rows (frames_per_batch) so that every learner finishes one"
        )
    order = torch.argsort(b * (L * N) + t0 * N + n, stable=True)
    b, n, t0, length = b[order], n[order], t0[order], length[order]
    rank = torch.arange(b.numel(), device=b.device) - torch.cumsum(counts, 0)[b] + counts[b]  # index within its learner
    keep = rank < H
    b, n, t0, length = b[keep], n[keep], t0[keep], length[keep]
    T = int(length.max())

    # gather [nl, H, T]: step s of an episode is t0 + s (the last real step repeated beyond its end)
    s = torch.arange(T, device=b.device)
    b_idx = b.reshape(nl, H, 1).expand(nl, H, T)
    n_idx = n.reshape(nl, H, 1).expand(nl, H, T)
    last = (t0 + length - 1).reshape(nl, H, 1)
    t_idx = torch.minimum(t0.reshape(nl, H, 1) + s, last)
    out = flat[b_idx, n_idx, t_idx]
    valid = s < length.reshape(nl, H, 1)  # (nl, H, T)
    if mask_key in td.keys(include_nested=True):
        valid = valid & out.get(mask_key).reshape(nl, H, T).to(torch.bool)
    pad = out.get(done_key)  # one flag per step, e.g. (nl, H, T, 1)
    out.set(done_key, pad | ~valid.reshape(pad.shape))
    init = out.get(is_init_key)
    out.set(is_init_key, (s == 0).expand(nl, H, T).reshape(init.shape))
    out.set(mask_key, valid)
    out = out.reshape(*B, H, T)
    names = td.names
    if any(name is not None for name in names):
        out.refine_names(*names)
    return out
