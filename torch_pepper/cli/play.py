"""``torch-pepper play DIR``: evaluate or render the saved mean policy of a gym run. Its
parser is built without torch; :func:`play` imports what it needs when it runs."""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path

from ..tasks import whole_number

__all__ = ["GIF_FRAMES", "PLAY", "add_play", "play", "save_video"]

PROG = "torch-pepper"

#: The command that plays a saved run's policy.
PLAY = "play"

#: ``play --render``: the most frames of an episode in the GIF (every k-th step beyond).
GIF_FRAMES = 250


def add_play(sub) -> None:
    text = "evaluate or render the saved mean policy of a gym run (its policies.pt)"
    p = sub.add_parser(PLAY, help=text, description=text + "; episode i is seeded S + i.")
    p.add_argument("folder", type=Path, metavar="DIR", help="the run's folder (its --out)")
    p.add_argument("--algorithm", metavar="A", help="which of the run's algorithms (default: its first)")
    p.add_argument("--trial", type=whole_number(0), metavar="N", help="which trial's policy (default: the best)")
    p.add_argument("--episodes", type=whole_number(1), default=1, metavar="N", help="episodes to play (default: 1)")
    p.add_argument("--seed", type=whole_number(0), metavar="S",
                   help="seed of the first episode (default: that of the run's final evaluation of the policy)")
    p.add_argument("--render", action="store_true",
                   help="also write the episodes' frames as an animated GIF, DIR/play.gif (DIR/play_A.gif with "
                   "--algorithm A; MuJoCo renders offscreen)")


def play(args) -> int:
    """``torch-pepper play``: one line per episode and the mean return (exit 0), or one line on
    stderr (exit 2: no saved policy, an unknown algorithm or trial, an env Gymnasium cannot make)."""
    import torch

    from ..envs.errors import EnvSetupError
    from ..playback.play import play_episodes
    from ..playback.saved_policy import load_policy

    torch.set_num_threads(1)
    try:
        actor = load_policy(args.folder, args.algorithm, trial=args.trial)
        seed = actor.seed if args.seed is None else args.seed
        # a GIF of at most GIF_FRAMES frames per episode
        every = math.ceil(actor.max_steps / GIF_FRAMES)
        played = play_episodes(actor.env, actor, episodes=args.episodes, seed=seed,
                               frames_at=range(0, actor.max_steps, every) if args.render else None)
    except (ValueError, EnvSetupError) as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    for i, e in enumerate(played):
        print(f"episode {i + 1} (seed {e.seed}): return {e.total:.6g} over {e.length} steps")
    print(f"mean return over {len(played)} episode{'s' * (len(played) > 1)}: "
          f"{sum(e.total for e in played) / len(played):.6g}")
    if args.render:
        name = "play.gif" if args.algorithm is None else f"play_{args.algorithm}.gif"
        path = save_video(args.folder / name, [f for e in played for f in e.frames.values()], played[0].fps / every)
        print(f"frames in {path}")
    return 0


def save_video(path: Path, frames: Sequence, fps: float) -> Path:
    """Write ``frames`` (``(H, W, 3)`` uint8 each) as an animated GIF at ``fps`` frames per
    second (atomically); returns ``path``."""
    from PIL import Image

    from ..experiment.storage import atomic_save

    if not frames:
        raise ValueError("save_video needs at least one frame")
    images = [Image.fromarray(f) for f in frames]
    atomic_save(lambda tmp: images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                                           duration=round(1000 / fps), loop=0), path)
    return Path(path)
