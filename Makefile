# Every target sets itself up first (venv at .venv, packages, GL libraries).
.PHONY: setup quickstart test test-core test-slow test-client lerobot-venv lint bench

setup:
	@bash scripts/setup.sh

quickstart: setup
	.venv/bin/resvla quickstart

test: setup
	.venv/bin/ruff check resvla scripts
	.venv/bin/python -m pytest -q

# The core concepts alone (math, anchor, normalizer, presets, the variant table, the policy's
# mechanics, old checkpoints, batch keys, broker, shared helpers, CLI dispatch), in seconds: no
# simulator, no second process, no training. `make test` keeps what is left out: the cross-process
# lock, pool and byte-identity tests, and the `learns` tests of policy_test.py and variants_test.py
# (every variant trained on the synthetic problem: learns, follows the instruction, reloads).
# Reuses .venv without running the set-up when it exists.
CORE_TESTS = resvla/spectral_test.py resvla/flow_test.py resvla/config_test.py resvla/cli_test.py \
	resvla/common/digest_test.py resvla/common/images_test.py resvla/common/jsonl_test.py \
	resvla/common/weights_test.py resvla/nn/anchor_test.py resvla/policy/normalize_test.py \
	resvla/policy/batch_test.py resvla/policy/broker_test.py resvla/policy/variants_test.py \
	resvla/policy/policy_test.py resvla/policy/old_checkpoint_test.py
CORE_SKIP = -m "not slow and not learns" \
	--deselect resvla/common/weights_test.py::test_the_same_tensors_give_the_same_bytes_in_every_process

test-core:
	@test -x .venv/bin/python || bash scripts/setup.sh
	.venv/bin/python -m pytest -q $(CORE_TESTS) $(CORE_SKIP)

test-slow: setup
	.venv/bin/python -m pytest -q -m slow

# The live openpi-client wire tests (msgpack bytes both ways, openpi's WebsocketClientPolicy and
# ActionChunkBroker against our server, openpi-style Meta-World client episodes). openpi-client pins numpy<2,
# so they run in their own .venv-client (numpy 1.26, with the serve and metaworld extras); the default .venv is
# numpy 2 and checks the codec against recorded bytes.
CLIENT_TESTS = resvla/serve/msgpack_numpy_test.py resvla/serve/server_test.py

test-client:
	@RESVLA_CLIENT=1 bash scripts/setup.sh
	.venv-client/bin/python -m pytest -q $(CLIENT_TESTS)

# Real LeRobot 0.6.1 (Python >= 3.12) at .venv-lerobot, by scripts/setup-lerobot.sh, for
# resvla/data/lerobot_check_test.py and resvla/peers/lerobot_venv_test.py, which skip without it
# (or point RESVLA_LEROBOT_PYTHON at another LeRobot interpreter).
lerobot-venv:
	bash scripts/setup-lerobot.sh .venv-lerobot

lint: setup
	.venv/bin/ruff check resvla scripts

bench: setup
	.venv/bin/resvla bench
