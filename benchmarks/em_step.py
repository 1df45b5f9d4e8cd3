"""One PePPER ``em_step`` for 30 learners x 25 rollouts x 50 steps (d = 26, p = 19, n = 11).

Reports, in one process on one thread:
- batched ``em_step`` (the 30 learners as one tensor program) vs the same update learner by
  learner in a Python loop (the plain baseline);
- the update's arithmetic (flops counted from the shapes) against this machine's measured
  matmul throughput: how far the update is from the arithmetic limit;
- ``pepper-adaptive``'s update (REPS with feature credit over all 50 rollouts: one REPS
  temperature per learner and step, found by bisection; cumulative step-size adaptation
  with the null of mirrored pairs) against the top-k one, against the same update without
  the step-size adaptation, and with the null of independent rollouts;
- the same update under a binding step control (``kl_bound`` and ``entropy_loss`` so tight
  that every learner's share of the old distribution is found by bisection, the worst case)
  against the plain ``pepper-adaptive`` one.

    python benchmarks/em_step.py [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from torch_pepper import PePPERLoss, PePPERPolicy
from torch_pepper.functional import feature_credit, reps_weights

B, H, K, T, D, P, N = 30, 50, 25, 50, 26, 19, 11


def timeit(fn, repeat: int, sync) -> float:
    fn()  # warm-up
    sync()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return best


def em_flops(b: int = B, k: int = K) -> float:
    """Multiply-adds x 2 of one update on the k selected rollouts (N_s = k T samples)."""
    ns = k * T
    per = (
        2 * ns * D * P  # sum w a phi^T
        + 2 * ns * P * P  # sum w phi phi^T
        + 2 * 2 * ns * P * D  # residuals from M_e and M'
        + 2 * ns * D * N  # W^T D^-1 r
        + 2 * ns * N * N  # posterior means (Cholesky solve)
        + 2 * ns * D * N  # sum w r Ez^T
        + 2 * ns * N * N  # sum w Ez Ez^T
        + 2 * ns * D  # diag sum w r r^T
    )
    return float(b * per)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from threadpoolctl import threadpool_limits

    threadpool_limits(args.threads)  # numpy's BLAS (pycma) as well
    torch.set_flush_denormal(True)
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    g = torch.Generator(device=dev).manual_seed(0)

    pol = PePPERPolicy(action_dim=D, feature_dim=P, latent_dim=N, batch_shape=(B,), generator=g, device=dev)
    theta = pol.sample_theta(H, g)
    phi = torch.softmax(torch.randn(T, P, device=dev, generator=g), -1).expand(B, H, T, P)
    td = TensorDict(
        {"features": phi, "action": (theta.unsqueeze(-3) @ phi.unsqueeze(-1)).squeeze(-1),
         ("next", "reward"): torch.rand(B, H, T, 1, device=dev, generator=g)},
        batch_size=[B, H, T], device=dev,
    )
    state = {k: v.clone() for k, v in pol.state_dict().items()}

    def batched():
        pol.load_state_dict(state)
        PePPERLoss(pol, elites=K).em_step(td)

    singles = []
    for b in range(B):
        one = PePPERPolicy(action_dim=D, feature_dim=P, latent_dim=N, device=dev)
        singles.append((one, PePPERLoss(one, elites=K), td[b], {k: v[b].clone() for k, v in state.items()}))

    def loop():
        for one, loss, tdb, st in singles:
            one.load_state_dict(st)
            loss.em_step(tdb)

    def adaptive(step_size="csa", mirrored=True):
        pol.load_state_dict(state)
        PePPERLoss(pol, weighting="reps", credit="features", exploration_centre=1.0, step_size=step_size,
                   mirrored=mirrored).em_step(td)

    def bounded():
        pol.load_state_dict(state)
        PePPERLoss(pol, weighting="reps", credit="features", exploration_centre=1.0, kl_bound=1e-3,
                   entropy_loss=1e-3).em_step(td)  # the bounds replace CSA (one step control)

    credit = feature_credit(td["next", "reward"][..., 0], phi).transpose(-1, -2)  # (B, T, H)
    t_batch = timeit(batched, args.repeat, sync)
    t_adaptive = timeit(adaptive, args.repeat, sync)
    t_no_csa = timeit(lambda: adaptive(None), args.repeat, sync)
    t_independent = timeit(lambda: adaptive(mirrored=False), args.repeat, sync)
    t_reps = timeit(lambda: reps_weights(credit, 1.0), args.repeat, sync)
    t_bounded = timeit(bounded, args.repeat, sync)
    t_loop = timeit(loop, max(2, args.repeat // 3), sync)

    # the arithmetic limit: this machine's matmul throughput, same dtype and threads
    a = torch.randn(1024, 1024, device=dev, generator=g)
    t_mm = timeit(lambda: a @ a, 5, sync)
    peak = 2 * 1024**3 / t_mm
    flops = em_flops()
    print(f"device {dev}, threads {args.threads}, float32; {B} learners x {H} rollouts ({K} kept) x {T} steps")
    print(f"batched em_step        {t_batch * 1e3:8.2f} ms")
    print(f"loop over learners     {t_loop * 1e3:8.2f} ms   ({t_loop / t_batch:.1f}x the batched time)")
    print(f"matmul throughput      {peak / 1e9:8.1f} GFLOP/s (1024^2 float32)")
    print(f"update arithmetic      {flops / 1e6:8.1f} MFLOP -> limit {flops / peak * 1e3:.2f} ms; "
          f"batched is {t_batch / (flops / peak):.1f}x the limit")
    print(f"pepper-adaptive step   {t_adaptive * 1e3:8.2f} ms   ({t_adaptive / t_batch:.1f}x the top-k step; "
          f"{em_flops(k=H) / peak * 1e3:.2f} ms limit for its {H} rollouts); of it the {B} x {T} "
          f"REPS temperatures {t_reps * 1e3:.2f} ms")
    print(f"  without CSA          {t_no_csa * 1e3:8.2f} ms   (CSA costs {t_adaptive / t_no_csa:.2f}x)")
    print(f"  independent rollouts {t_independent * 1e3:8.2f} ms   (the mirrored pairs' null costs "
          f"{t_adaptive / t_independent:.2f}x)")
    print(f"bounded adaptive step  {t_bounded * 1e3:8.2f} ms   ({t_bounded / t_no_csa:.2f}x the step without CSA, "
          f"every learner's KL bound binding)")


if __name__ == "__main__":
    main()
