"""One worker's episodes in lock-step: frames rendered only where a policy call or a video reads them."""

import imageio.v2 as imageio
import pytest
import torch

from resvla.eval.evaluate import evaluate
from resvla.eval.evaluate_test import TIMING, episode_lines, tiny_policy
from resvla.eval.options import EnvOptions, RunOptions


def _chunk_logging_policy():
    """The tiny policy (same weights), keeping every chunk it samples: the actions an episode executes."""
    from resvla.policy.policy import Policy

    class ChunkLog(Policy):
        def sample(self, batch, nfe=None, generator=None, **kw):
            chunk = super().sample(batch, nfe=nfe, generator=generator, **kw)
            self.chunks.append(chunk.clone())
            return chunk

    policy = ChunkLog(tiny_policy().config)
    policy.load_state_dict(tiny_policy().state_dict())
    policy.chunks = []
    return policy


@pytest.mark.parametrize("perturb", [None, "sensor_noise=5,camera=2"])
def test_skipping_unread_frames_keeps_the_episodes_and_renders_fewer(tmp_path, monkeypatch, perturb):
    """Frames the policy never reads are not rendered; records, actions and videos are those of rendering
    every step (RESVLA_RENDER_EVERY_STEP=1). Seed offset 2: reach draws Gaussian sensor noise (fresh
    noise per frame) for both episodes, push Gaussian and fog; episode 0 of each task records a video
    (every frame rendered), episode 1 skips."""
    from resvla.envs.metaworld.env import frames_rendered
    from resvla.eval.rollout import RENDER_EVERY_STEP

    def run(name: str, every: bool):
        monkeypatch.setenv(RENDER_EVERY_STEP, "1" if every else "0")
        policy, before = _chunk_logging_policy(), frames_rendered()
        evaluate(policy, "reach-v3,push-v3", 2, env=EnvOptions(max_episode_steps=24, seed_offset=2, perturb=perturb),
                 run=RunOptions(workers=1, envs_per_worker=2, out_dir=tmp_path / name, videos=1, progress=False))
        rows = sorted(({k: v for k, v in r.items() if k not in TIMING} for r in episode_lines(tmp_path / name)),
                      key=lambda r: (r["task"], r["seed"]))
        videos = {p.name: imageio.mimread(p) for p in sorted((tmp_path / name / "videos").iterdir())}
        return rows, torch.cat(policy.chunks), videos, frames_rendered() - before

    rows, chunks, videos, renders = run("skip", every=False)
    rows_all, chunks_all, videos_all, renders_all = run("all", every=True)
    assert len(rows) == 4 and rows == rows_all
    assert torch.equal(chunks, chunks_all)  # bit-identical actions
    assert videos.keys() == videos_all.keys() == {"reach-v3_ep000.mp4", "push-v3_ep000.mp4"}
    for name, frames in videos.items():
        assert len(frames) == 25 and all((a == b).all() for a, b in zip(frames, videos_all[name]))
    # Per episode: the reset frame, one per perturbation that moves the camera at reset, and 24 step frames
    # (every step) or one per chunk (6 chunks of 4 steps); the two video episodes render every step.
    per_reset = 1 + (perturb is not None)
    assert renders_all == 4 * (per_reset + 24)
    assert renders == 2 * (per_reset + 24) + 2 * (per_reset + 6)
    if perturb is None:
        assert len({r["return"] for r in rows}) == 4  # the episodes differ: a real check
