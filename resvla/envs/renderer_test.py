import subprocess
import sys

import pytest

# One env per simulator that renders through resvla.envs.renderer.
ENVS = {"metaworld": ("reach-v3", ("corner",)), "aloha": ("aloha-transfer-cube", ("top",))}


@pytest.mark.parametrize("simulator", sorted(ENVS))
def test_exit_is_quiet_when_another_library_terminates_egl_first(simulator):
    """robosuite (LIBERO) registers its own `eglTerminate` at exit when it first makes a context; one made
    after an env rendered runs first, and closing the env's renderer then printed three 'Exception ignored'
    EGL tracebacks. The exit handler is reproduced by registering the same real call after the env rendered."""
    task, cameras = ENVS[simulator]
    code = (
        "import atexit\n"
        "from resvla.envs import make_env\n"
        "from resvla.envs.protocol import EnvSettings\n"
        f"env = make_env({task!r}, EnvSettings(cameras={cameras!r}, image_size=16))\n"
        "env.reset(seed=0)\n"
        "import mujoco.egl as egl\n"
        "if egl.EGL_DISPLAY is None:\n"
        "    print('no-egl', flush=True)\n"
        "else:\n"
        "    atexit.register(egl.EGL.eglTerminate, egl.EGL_DISPLAY)\n"
        "    print('rendered', flush=True)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    if "no-egl" in done.stdout:
        pytest.skip("MuJoCo is not rendering on EGL here: no EGL display to terminate")
    assert "rendered" in done.stdout
    assert "Exception ignored" not in done.stderr and "EGLError" not in done.stderr, done.stderr[-2000:]
