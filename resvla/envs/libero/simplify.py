"""Simplified visual meshes for LIBERO's cameras: the `render="simplified"` mode of `LiberoEnv`.

A LIBERO frame draws ~300–400 k mesh faces on a software rasteriser, and its cost is per-vertex work, not pixels
(docs/libero.md, "Renders at the floor"). This module rewrites the model XML that robosuite compiles (through
robosuite's own hook, `set_xml_processor`) so that each *visual-only* mesh asset points at a copy decimated once
by quadric error (the `fast-simplification` library) and cached on disk. Cameras, lights, materials and textures
are untouched.

Physics is untouched too: a mesh is replaced only if every geom that uses it says `contype="0"
conaffinity="0"` and a `group` outside the compiler's `inertiagrouprange` (robosuite's visual geoms: group 1,
inertia from group 0 only), so no collision shape or mass changes. Any other mesh keeps its file.

The cache (`$RESVLA_MESH_CACHE`, default `~/.cache/resvla/meshes`) holds `<sha256 of the source file>-r<kept
ratio>-v<VERSION>.msh` (MuJoCo's binary mesh format: vertices, texture coordinates, faces) beside a
`.sha256` file with the digest of that .msh. An entry whose digest does not match (truncated, overwritten) is
rebuilt with a one-line warning, never used. A changed source mesh has another digest, so another entry.
An entry is checked and built under a blocking lock on the cache (`.lock`, `fcntl.flock`): `resvla collect`'s
workers start on the same meshes at once, and without it one saw the other's entry before its digest was
written and rebuilt it as corrupt (measured: three such warnings in the first minute of a 2-worker collection).

The mesh readers are hand-written (no mesh I/O library is a dependency; the formats are simple): binary STL,
OBJ (`v`, `vt`, polygon `f`, triangulated as a fan), and MuJoCo's .msh.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import os
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from resvla.common.atomic import write_atomically
from resvla.common.digest import file_sha256
from resvla.common.lock import waiting_lock
from resvla.errors import UserError

RATIO = 0.1  # fraction of a mesh's faces kept (docs/libero.md measures it)
MIN_FACES = 100  # meshes this small are drawn as they are: nothing to gain
VERSION = 1  # bump when the decimation or the file layout changes: old entries are then never read
EXTENSIONS = (".stl", ".obj", ".msh")


def require() -> None:
    """A one-line error when the optional library is missing."""
    try:
        import fast_simplification  # noqa: F401
    except ImportError:
        raise UserError("render='simplified' needs fast-simplification: pip install 'resvla[libero]' "
                        "(or pip install fast-simplification)") from None


def cache_dir() -> Path:
    env = os.environ.get("RESVLA_MESH_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "resvla" / "meshes"


# --- reading and writing meshes -------------------------------------------------------------------------------

def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices (n, 3), faces (m, 3), texcoords (n, 2) or None), vertices welded (equal position and texcoord
    → one vertex), so that the decimation sees one connected surface; seams between texcoords stay edges."""
    path = Path(path)
    ext = path.suffix.lower()
    data = path.read_bytes()
    if ext == ".msh":
        verts, faces, uv = _parse_msh(data)
    elif ext == ".stl":
        verts, faces, uv = _parse_stl(data), None, None
        faces = np.arange(len(verts)).reshape(-1, 3)
    elif ext == ".obj":
        verts, faces, uv = _parse_obj(data)
    else:
        raise ValueError(f"unsupported mesh format {ext!r}")
    return _weld(verts, faces, uv)


def _parse_msh(data: bytes):
    if len(data) < 16:
        raise ValueError("a .msh file shorter than its header")
    nv, nn, nt, nf = (int(x) for x in np.frombuffer(data, np.int32, 4))
    if min(nv, nn, nt, nf) < 0 or nn not in (0, nv) or nt not in (0, nv):
        raise ValueError(f"bad .msh header {nv, nn, nt, nf}")
    if len(data) != 16 + 4 * (3 * nv + 3 * nn + 2 * nt + 3 * nf):
        raise ValueError("a .msh file whose size does not match its header")
    floats = np.frombuffer(data, np.float32, 3 * nv + 3 * nn + 2 * nt, 16)
    verts = floats[: 3 * nv].reshape(-1, 3).astype(np.float64)
    uv = floats[3 * nv + 3 * nn:].reshape(-1, 2).astype(np.float64) if nt else None
    faces = np.frombuffer(data, np.int32, 3 * nf, 16 + 4 * floats.size).reshape(-1, 3).astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise ValueError("a .msh face names a vertex it does not have")
    if not np.isfinite(floats).all():
        raise ValueError("a .msh file with non-finite numbers")
    return verts, faces, uv


def _parse_stl(data: bytes) -> np.ndarray:
    """Binary STL: 80-byte header, a count, 50 bytes per triangle (normal, 3 vertices, attribute)."""
    if len(data) < 84 or data[:5] == b"solid" and len(data) != 84 + 50 * int.from_bytes(data[80:84], "little"):
        raise ValueError("an ASCII or truncated STL (only binary STL is read)")
    n = int.from_bytes(data[80:84], "little")
    rec = np.frombuffer(data, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), n, 84)
    return rec["v"].reshape(-1, 3).astype(np.float64)


def _parse_obj(data: bytes):
    v, vt, corners = [], [], []  # corners: (vertex index, texcoord index) per face corner, fans triangulated
    for line in io.StringIO(data.decode("utf-8", "replace")):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            ids = []
            for p in parts[1:]:
                fields = p.split("/")
                vi = int(fields[0])
                ti = int(fields[1]) if len(fields) > 1 and fields[1] else 0
                ids.append((vi - 1 if vi > 0 else len(v) + vi, ti - 1 if ti > 0 else len(vt) + ti if ti else -1))
            corners += [c for k in range(1, len(ids) - 1) for c in (ids[0], ids[k], ids[k + 1])]
    corners = np.asarray(corners, dtype=np.int64).reshape(-1, 2)
    verts = np.asarray(v, dtype=np.float64)[corners[:, 0]]
    uv = None
    if vt and (corners[:, 1] >= 0).all():
        # MuJoCo flips an OBJ's v coordinate when it loads it; a .msh is taken as it is
        uv = np.asarray(vt, dtype=np.float64)[corners[:, 1]] * [1.0, -1.0] + [0.0, 1.0]
    return verts, np.arange(len(verts)).reshape(-1, 3), uv


def _weld(verts, faces, uv):
    keys = verts if uv is None else np.hstack([verts, uv])
    unique, index, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    return verts[index], faces, None if uv is None else uv[index]


def msh_bytes(verts: np.ndarray, faces: np.ndarray, uv: np.ndarray | None) -> bytes:
    """MuJoCo's .msh layout; no normals (MuJoCo computes them, as for an STL)."""
    header = np.array([len(verts), 0, 0 if uv is None else len(verts), len(faces)], np.int32)
    parts = [header, verts.astype(np.float32)] + ([] if uv is None else [uv.astype(np.float32)])
    return b"".join(a.tobytes() for a in parts) + faces.astype(np.int32).tobytes()


# --- decimation and the cache ---------------------------------------------------------------------------------

def decimate(verts, faces, uv, ratio: float):
    """Quadric decimation to `ratio` of the faces; each kept vertex keeps its texture coordinate."""
    import fast_simplification

    target = max(MIN_FACES, math.ceil(ratio * len(faces)))
    if len(faces) <= target:
        return verts, faces, uv
    _, _, collapses = fast_simplification.simplify(verts, faces, target_count=target, return_collapses=True)
    new_verts, new_faces, mapping = fast_simplification.replay_simplification(verts, faces, collapses)
    new_uv = None
    if uv is not None:  # the vertex a collapse keeps (collapses[:, 0]) carries its own texcoord into the result
        survivors = np.setdiff1d(np.flatnonzero(mapping >= 0), collapses[:, 1] if len(collapses) else [])
        new_uv = np.zeros((len(new_verts), 2))
        new_uv[mapping[survivors]] = uv[survivors]
    return np.asarray(new_verts), np.asarray(new_faces), new_uv


def entry_name(source_sha256: str, ratio: float) -> str:
    return f"{source_sha256}-r{ratio:g}-v{VERSION}.msh"


def simplified_file(source: str | Path, ratio: float = RATIO, cache: str | Path | None = None) -> Path:
    """The cached simplified copy of `source` (built on the first call for this content and ratio)."""
    cache = Path(cache) if cache is not None else cache_dir()
    path = cache / entry_name(file_sha256(source), ratio)
    digest_file = path.with_name(path.name + ".sha256")
    with contextlib.ExitStack() as held:
        try:  # one process at a time checks or builds an entry (the module docstring says why)
            cache.mkdir(parents=True, exist_ok=True)
            held.enter_context(waiting_lock(cache / ".lock"))
        except OSError:  # a read-only cache (shared, prebuilt) is only read: nothing is built there to guard
            pass
        if path.exists() or digest_file.exists():
            try:
                if file_sha256(path) == digest_file.read_text().strip():
                    return path
            except OSError:
                pass
            warnings.warn(f"mesh cache entry {path} is corrupt (its digest does not match); rebuilding it",
                          RuntimeWarning, stacklevel=2)
        data = msh_bytes(*decimate(*read_mesh(source), ratio))
        write_atomically(path, lambda f: f.write(data))
        write_atomically(digest_file, lambda f: f.write(hashlib.sha256(data).hexdigest().encode() + b"\n"))
    return path


# --- the model XML --------------------------------------------------------------------------------------------

def _inertia_groups(root: ET.Element) -> tuple[int, int]:
    lo, hi = 0, 5  # MuJoCo's default inertiagrouprange
    for c in root.iter("compiler"):
        if c.get("inertiagrouprange"):
            lo, hi = (int(x) for x in c.get("inertiagrouprange").split())
    return lo, hi


def visual_meshes(root: ET.Element) -> set[str]:
    """Mesh assets used only by geoms that neither collide nor weigh (see the module docstring)."""
    lo, hi = _inertia_groups(root)
    visual, other = set(), set()
    for el in root.iter():
        name = el.get("mesh")
        if name is None:
            continue
        g = el.get("group")
        ok = (el.tag == "geom" and el.get("contype") == "0" and el.get("conaffinity") == "0"
              and g is not None and g.lstrip("-").isdigit() and not lo <= int(g) <= hi)
        (visual if ok else other).add(name)
    return visual - other


class XmlSimplifier:
    """robosuite's xml processor: model XML in, XML with visual meshes swapped for cached copies out. Remembers
    the files it resolved (source and entry unchanged on disk → no hashing again), so every hard reset after the
    first costs an XML parse."""

    def __init__(self, ratio: float = RATIO, cache: str | Path | None = None):
        if not 0.0 < float(ratio) <= 1.0:
            raise UserError(f"mesh ratio {ratio} is out of range (0, 1]")
        self.ratio = float(ratio)
        self.cache = Path(cache) if cache is not None else cache_dir()
        self._known: dict[tuple, tuple[Path, tuple]] = {}

    def _stat(self, p: Path) -> tuple:
        s = p.stat()
        return s.st_size, s.st_mtime_ns, s.st_ino

    def resolve(self, source: Path) -> Path:
        key = (str(source), self._stat(source))
        hit = self._known.get(key)
        if hit is not None and hit[0].exists() and self._stat(hit[0]) == hit[1]:
            return hit[0]
        path = simplified_file(source, self.ratio, self.cache)
        self._known[key] = (path, self._stat(path))
        return path

    def __call__(self, xml: str) -> str:
        root = ET.fromstring(xml)
        visual = visual_meshes(root)
        changed = False
        for mesh in root.iter("mesh"):
            src = mesh.get("file")
            if mesh.get("name") not in visual or not src or not os.path.isabs(src):
                continue
            if Path(src).suffix.lower() not in EXTENSIONS:
                continue
            try:
                mesh.set("file", str(self.resolve(Path(src))))
                changed = True
            except ValueError as e:  # a mesh we cannot read is drawn as it is
                warnings.warn(f"{src}: {e}; drawn unsimplified", RuntimeWarning, stacklevel=2)
        return ET.tostring(root, encoding="unicode") if changed else xml
