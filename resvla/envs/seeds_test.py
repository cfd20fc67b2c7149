import pytest

from resvla.envs.seeds import episode_seed


def test_train_and_eval_seeds_never_overlap():
    tasks = ["reach-v3", "push-v3", "mw-lang/reach-red"]
    train = {episode_seed(t, "train", i, b) for t in tasks for i in range(300) for b in (0, 1)}
    evals = {episode_seed(t, "eval", i, b) for t in tasks for i in range(300) for b in (0, 1)}
    assert len(train) == len(evals) == 3 * 300 * 2  # all distinct within a split
    assert not train & evals


def test_seeds_are_stable_ints_that_fit_int64():
    s = episode_seed("reach-v3", "train", 7)
    assert s == episode_seed("reach-v3", "train", 7)
    assert isinstance(s, int) and 0 <= s < 2**63
    assert s != episode_seed("reach-v3", "train", 7, base_seed=1)


def test_bad_arguments():
    with pytest.raises(ValueError):
        episode_seed("reach-v3", "test", 0)
    with pytest.raises(ValueError):
        episode_seed("reach-v3", "train", -1)
