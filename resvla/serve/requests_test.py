"""Decoding and checking one request without a server (the socket path is in server_test.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from resvla.common.images import resize_like_policy
from resvla.policy.config import make_config
from resvla.serve import msgpack_numpy
from resvla.serve.keymaps import BadRequest, load_keymap
from resvla.serve.requests import BATCH, MAX_ROWS, RNG_STATE, decode, image_tensor, prepare, stack

CAM = "observation.images.corner2"
CFG = make_config("resvla", image_keys=(CAM,), image_size=(32, 32), state_dim=4, action_dim=4)
KEYMAP = load_keymap("metaworld")


def observation(rng: np.random.Generator, size: int = 32, task: str = "reach the goal") -> dict:
    return {CAM: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation.state": rng.standard_normal(4).astype(np.float32), "task": task}


def test_decode_round_trips_an_observation_and_refuses_what_is_not_one():
    obs = observation(np.random.default_rng(0))
    got = decode(msgpack_numpy.packb(obs))
    np.testing.assert_array_equal(got[CAM], obs[CAM])
    assert got["task"] == obs["task"]
    object_array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    for frame, why in (("text", "binary msgpack frame"), (b"\xc1\xc1", "not a msgpack message"),
                       (msgpack_numpy.packb([1, 2]), "must be a map"),
                       (msgpack_numpy.packb({CAM: object_array}), "dtype object is not allowed")):
        with pytest.raises(BadRequest, match=why):
            decode(frame)


def test_an_image_in_any_layout_becomes_the_policys_tensor():
    img = np.random.default_rng(1).integers(0, 256, (64, 48, 3), dtype=np.uint8)
    want = resize_like_policy(torch.from_numpy(img.transpose(2, 0, 1).copy()).float() / 255, (32, 32))
    for sent in (img, img.transpose(2, 0, 1), img.astype(np.float32) / 255):
        torch.testing.assert_close(image_tensor(sent, (32, 32), CAM), want, rtol=0, atol=1e-6)
    with pytest.raises(BadRequest, match="must lie in"):
        image_tensor(img.astype(np.float32), (32, 32), CAM)


def test_prepare_one_observation_and_a_batch():
    rng = np.random.default_rng(2)
    one = prepare({**observation(rng), "seed": 7}, KEYMAP, CFG)
    assert one.single and one.seed == 7 and not one.batchable and len(one.rows) == 1
    assert one.rows[0].images[CAM].shape == (3, 32, 32) and one.rows[0].state.shape == (4,)
    g = torch.Generator().manual_seed(3)
    many = prepare({BATCH: [observation(rng, task=f"t{i}") for i in range(3)],
                    RNG_STATE: g.get_state().numpy()}, KEYMAP, CFG)
    assert not many.single and many.seed is None and torch.equal(many.rng_state, g.get_state())
    batch = stack(many.rows, CFG)
    assert batch[CAM].shape == (3, 3, 32, 32) and batch["observation.state"].shape == (3, 4)
    assert batch["task"] == ["t0", "t1", "t2"]
    assert prepare(observation(rng), KEYMAP, CFG).batchable


@pytest.mark.parametrize("change, why", [
    ({"seed": -1}, "seed must be an integer"),
    ({"seed": True}, "seed must be an integer"),
    ({RNG_STATE: np.zeros(7, np.uint8)}, "not a torch CPU generator state"),
    ({RNG_STATE: np.zeros((2, 2), np.uint8)}, "1-d uint8"),
    ({"observation.state": np.zeros(5, np.float32)}, "state has 5 values"),
    ({"observation.state": [[1.0, 2.0], [3.0]]}, "ragged"),
    ({"task": 3}, "must be a string"),
])
def test_prepare_refuses_a_bad_observation(change, why):
    with pytest.raises(BadRequest, match=why):
        prepare({**observation(np.random.default_rng(4)), **change}, KEYMAP, CFG)


def test_a_bad_row_of_a_batch_is_named_and_the_batch_size_is_bounded():
    rng = np.random.default_rng(5)
    rows = [observation(rng), {**observation(rng), "observation.state": "up"}]
    with pytest.raises(BadRequest, match=r"__batch__\[1\]: state"):
        prepare({BATCH: rows}, KEYMAP, CFG)
    for rows in ([], [observation(rng)] * (MAX_ROWS + 1), "not a list"):
        with pytest.raises(BadRequest, match="must be a list of 1 to"):
            prepare({BATCH: rows}, KEYMAP, CFG)
