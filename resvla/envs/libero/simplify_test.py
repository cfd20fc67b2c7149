"""The mesh cache on tiny synthetic meshes (milliseconds), and one LIBERO build (seconds; skipped without LIBERO)."""

import inspect
import os
import sys
import threading
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("fast_simplification")

from resvla.envs.libero import simplify  # noqa: E402
from resvla.errors import UserError  # noqa: E402


def sphere(n=24):
    """A UV sphere: (n+1)² vertices on a grid, texcoords = the grid coordinates, 2·n² triangles."""
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    th, ph = 2 * np.pi * u.ravel(), np.pi * v.ravel()
    verts = np.stack([np.sin(ph) * np.cos(th), np.sin(ph) * np.sin(th), np.cos(ph)], 1)
    i = np.arange(n * (n + 1)).reshape(n, n + 1)[:, :n].ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i + 1, i + n + 2, i + n + 1], 1)])
    return verts, faces, np.stack([u.ravel(), v.ravel()], 1)


def write_obj(path, verts, faces, uv):
    lines = [f"v {a} {b} {c}" for a, b, c in verts] + [f"vt {a} {1 - b}" for a, b in uv]
    lines += ["f " + " ".join(f"{k + 1}/{k + 1}" for k in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")


def write_stl(path, verts, faces):
    rec = np.zeros(len(faces), np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["v"] = verts[faces]
    path.write_bytes(b"\0" * 80 + len(faces).to_bytes(4, "little") + rec.tobytes())


@pytest.fixture
def meshes(tmp_path):
    verts, faces, uv = sphere()
    write_obj(tmp_path / "s.obj", verts, faces, uv)
    write_stl(tmp_path / "s.stl", verts, faces)
    (tmp_path / "s.msh").write_bytes(simplify.msh_bytes(verts, faces, uv))
    return tmp_path


@pytest.mark.parametrize("name", ["s.obj", "s.stl", "s.msh"])
def test_simplified_copy_is_smaller_and_valid(meshes, name):
    src = meshes / name
    full = simplify.read_mesh(src)
    out = simplify.simplified_file(src, ratio=0.2, cache=meshes / "cache")
    verts, faces, uv = simplify.read_mesh(out)
    assert len(faces) <= 0.25 * len(full[1]) and len(faces) >= simplify.MIN_FACES
    assert (uv is None) == (name == "s.stl")
    if uv is not None:  # each kept vertex keeps a texcoord of the original surface: inside the unit square
        assert uv.min() >= 0 and uv.max() <= 1
    assert np.abs(np.linalg.norm(verts, axis=1) - 1).max() < 0.1  # still the unit sphere


def test_obj_texcoords_read_as_mujoco_reads_them(meshes):
    # write_obj stores 1 - v; MuJoCo flips an OBJ's v back on load, and so does read_mesh
    def rows(mesh):  # (position, texcoord) per welded vertex, in a fixed order (the .msh holds float32)
        r = np.hstack([mesh[0], mesh[2]]).astype(np.float32)
        return r[np.lexsort(r.T[::-1])]

    np.testing.assert_allclose(rows(simplify.read_mesh(meshes / "s.obj")), rows(simplify.read_mesh(meshes / "s.msh")),
                               atol=1e-6)


def test_cache_is_reused_and_keyed_by_content(meshes):
    src, cache = meshes / "s.obj", meshes / "cache"
    first = simplify.simplified_file(src, cache=cache)
    stamp = first.stat().st_mtime_ns, first.stat().st_ino
    again = simplify.simplified_file(src, cache=cache)
    assert again == first and (again.stat().st_mtime_ns, again.stat().st_ino) == stamp  # read, not rebuilt
    src.write_text(src.read_text().replace("v 0.0 0.0 1.0", "v 0.0 0.0 1.5", 1))
    changed = simplify.simplified_file(src, cache=cache)
    assert changed != first and first.exists()  # another content, another entry
    other_ratio = simplify.simplified_file(src, ratio=0.5, cache=cache)
    assert other_ratio != changed


@pytest.mark.parametrize("damage", ["truncate", "flip", "digest"])
def test_corrupt_entry_is_rebuilt_never_used(meshes, damage):
    src, cache = meshes / "s.stl", meshes / "cache"
    entry = simplify.simplified_file(src, cache=cache)
    good = entry.read_bytes()
    if damage == "truncate":
        entry.write_bytes(good[: len(good) // 2])
    elif damage == "flip":
        entry.write_bytes(good[:40] + bytes([good[40] ^ 0xFF]) + good[41:])
    else:
        entry.with_name(entry.name + ".sha256").unlink()
    with pytest.warns(RuntimeWarning, match="corrupt") as caught:
        again = simplify.simplified_file(src, cache=cache)
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    assert again == entry and entry.read_bytes() == good
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        simplify.simplified_file(src, cache=cache)  # repaired: no warning


def test_two_builders_at_once_see_no_corruption(meshes, monkeypatch):
    """`resvla collect`'s workers build the same entry at the same moment: the second waits for the first's entry
    and its digest (before the cache lock it read the entry without its digest and rebuilt it as corrupt)."""
    src, cache = meshes / "s.obj", meshes / "cache"
    entry_written, go_on = threading.Event(), threading.Event()
    real = simplify.write_atomically

    def slow(path, write):  # the first build pauses between its entry and its digest
        real(path, write)
        if path.suffix == ".msh" and not entry_written.is_set():
            entry_written.set()
            go_on.wait(5)

    monkeypatch.setattr(simplify, "write_atomically", slow)
    got = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = threading.Thread(target=lambda: got.append(simplify.simplified_file(src, cache=cache)))
        first.start()
        assert entry_written.wait(5)
        second = threading.Thread(target=lambda: got.append(simplify.simplified_file(src, cache=cache)))
        second.start()
        second.join(0.5)  # without the lock it would have warned and rebuilt by now
        go_on.set()
        first.join(5)
        second.join(5)
    assert [str(w.message) for w in caught if "corrupt" in str(w.message)] == []
    assert len(got) == 2 and got[0] == got[1] and simplify.file_sha256(got[0]) == got[0].with_name(
        got[0].name + ".sha256").read_text().strip()


MODEL = """<mujoco><compiler inertiagrouprange="0 0"/>
<asset>
  <mesh name="vis" file="{d}/s.obj"/><mesh name="col" file="{d}/s.stl"/><mesh name="both" file="{d}/s.msh"/>
</asset>
<worldbody><body name="b"><freejoint/>
  <geom type="mesh" mesh="col" group="0"/>
  <geom type="mesh" mesh="vis" contype="0" conaffinity="0" group="1"/>
  <geom type="mesh" mesh="both" contype="0" conaffinity="0" group="1"/>
  <geom type="mesh" mesh="both" group="0"/>
</body></worldbody></mujoco>"""


def test_xml_swaps_visual_meshes_only_and_keeps_physics(meshes):
    mujoco = pytest.importorskip("mujoco")
    xml = MODEL.format(d=meshes)
    out = simplify.XmlSimplifier(cache=meshes / "cache")(xml)
    files = {m.get("name"): m.get("file") for m in ET.fromstring(out).iter("mesh")}
    assert str(meshes / "cache") in files["vis"]  # visual only: swapped
    assert files["col"].startswith(f"{meshes}/s.stl") and files["both"].startswith(f"{meshes}/s.msh")
    full, simple = mujoco.MjModel.from_xml_string(xml), mujoco.MjModel.from_xml_string(out)
    assert simple.mesh_facenum[0] < full.mesh_facenum[0] and (simple.mesh_facenum[1:] == full.mesh_facenum[1:]).all()
    np.testing.assert_array_equal(simple.body_mass, full.body_mass)
    np.testing.assert_array_equal(simple.body_inertia, full.body_inertia)
    no_visual = xml.replace('group="1"', 'group="0"')  # every mesh now weighs: the XML comes back as it was
    assert simplify.XmlSimplifier(cache=meshes / "cache")(no_visual) == no_visual


def test_missing_library_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "fast_simplification", None)  # what `import` sees when it is not installed
    with pytest.raises(UserError, match="fast-simplification"):
        simplify.require()


def test_libero_env_simplified_build(tmp_path, monkeypatch):
    """One real build, through the settings the CLI's --render fills: the simplified model draws fewer faces;
    everything physical, and the protocol XML, as is."""
    pytest.importorskip("libero.libero")
    mujoco = pytest.importorskip("mujoco")
    from resvla.envs import EnvSettings, make_env
    from resvla.envs.libero.env import LiberoEnv

    assert inspect.signature(LiberoEnv).parameters["render"].default == "protocol"
    with pytest.raises(UserError, match="render"):
        LiberoEnv("libero_spatial/0", cameras=None, render="fast")
    monkeypatch.setenv("RESVLA_MESH_CACHE", str(tmp_path))
    env = make_env("libero_spatial/0", EnvSettings(render="simplified"))  # no camera: LiberoEnv(cameras=None)
    try:
        assert isinstance(env.unwrapped, LiberoEnv) and env.unwrapped.render_kind == "simplified"
        inner = env.unwrapped.libero_env.env
        protocol_xml = inner.model.get_xml()  # what the protocol render compiles: robosuite's own files
        assert str(tmp_path) not in protocol_xml
        full, simple = mujoco.MjModel.from_xml_string(protocol_xml), inner.sim.model._model
        assert simple.mesh_facenum.sum() < 0.3 * full.mesh_facenum.sum()
        assert os.listdir(tmp_path)
        for field in ("body_mass", "body_inertia", "body_ipos", "geom_contype", "geom_conaffinity"):
            np.testing.assert_array_equal(getattr(simple, field), getattr(full, field), err_msg=field)
        collide = (full.geom_contype != 0) | (full.geom_conaffinity != 0)
        np.testing.assert_array_equal(simple.geom_size[collide], full.geom_size[collide])
        np.testing.assert_array_equal(simple.geom_dataid[collide], full.geom_dataid[collide])
        for m in simple.geom_dataid[collide & (full.geom_type == mujoco.mjtGeom.mjGEOM_MESH)]:
            assert simple.mesh_facenum[m] == full.mesh_facenum[m]  # collision meshes unchanged
    finally:
        env.close()
