"""LeRobot v2.1 → v3.0: `resvla convert-v21 SRC --out DST`, offline.

LeRobot ≤ 0.2 wrote datasets with codebase_version "v2.1": one parquet per episode
(`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`), one mp4 per episode and
camera (`videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`), and JSON-lines
metadata (`meta/episodes.jsonl`, `meta/tasks.jsonl`, `meta/episodes_stats.jsonl`). v3.0 (what
`resvla.data.reader` reads) joins episodes into bigger files and locates each episode by frame
indices and video timestamps.

The rules are those of LeRobot's own converter (`convert_dataset_v21_to_v30.py`):
- tasks: `meta/tasks.parquet`, the task string as the pandas index, `task_index` column.
- data: the episodes' parquet files back to back, a new `file-NNN` when the next episode would take the
  file to `data_files_size_in_mb` (uncompressed parquet size, LeRobot's measure); a new chunk folder
  every `chunks_size` files. Rows are copied as they are (their `index`, `episode_index`, `task_index`).
- videos: per camera, the episodes' mp4s joined by stream copy (no re-encoding) up to
  `video_files_size_in_mb` on disk; episode e of a file starts at `from_timestamp` = the summed
  durations of the episodes before it in that file (each mp4's stream duration, read with PyAV when
  installed, else length / fps, which is what LeRobot's encoder gives).
- episodes metadata: episode_index, data/chunk_index, data/file_index, dataset_from_index,
  dataset_to_index, videos/<cam>/{chunk_index, file_index, from_timestamp, to_timestamp}, the
  episodes.jsonl entry (tasks, length, …), `stats/<feature>/<stat>` from episodes_stats.jsonl,
  meta/episodes/{chunk_index, file_index}.
- stats.json: the episodes' stats aggregated as LeRobot does (min of mins, max of maxes, count-weighted
  mean, pooled variance, summed count). v2.1 has no quantiles; we add exact q01…q99 of every numeric
  feature computed from the frames (resvla's `quantile` normalization needs them; LeRobot's loader
  ignores keys it does not use).
- info.json: codebase_version "v3.0", `total_chunks`/`total_videos` dropped, `data_files_size_in_mb`,
  `video_files_size_in_mb`, v3 `data_path`/`video_path`, integer fps, `fps` on every non-video feature.

Beyond LeRobot's converter: the episode files are located through `data_path`/`video_path` and
episodes.jsonl (not a glob), so a missing file is named; row counts, and each mp4's whole frames
(`_probe_video`: a truncated mp4 keeps its index and would join as a short video), are checked against the
episodes' lengths; the result is written into a hidden sibling folder and renamed onto DST at the
end (a failure leaves no DST), and a non-empty DST is refused. The source is never modified.
Every problem with the input is a one-line `UserError`.

One module (over 500 lines) because it is one format mapping, rule by rule as above: the v2.1 reading and
v3.0 writing share the episode index, file sizes and timestamps, and splitting them would scatter that one
mapping.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from resvla.data import stats as st
from resvla.data.reader import read_info
from resvla.data.schema import (
    CHUNKS_SIZE,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    arrow_type,
    hf_feature,
    write_json,
)
from resvla.data.video import concat_videos, run_ffmpeg
from resvla.errors import UserError

V21 = "v2.1"
V30 = "v3.0"
EPISODES_JSONL, TASKS_JSONL, EPISODES_STATS_JSONL = "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl"
LEGACY_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
LEGACY_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
NUMERIC = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
           "float16", "float32", "float64")
# info.json keys in the order LeRobot (and resvla's writer) write them; the rest follow as they came.
INFO_ORDER = ("codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
              "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
              "robot_type", "splits")


# --------------------------------------------------------------------------- reading v2.1


def _load_info(src: Path) -> dict:
    if not src.is_dir():
        raise UserError(f"no dataset at {src} (not a folder)")
    info, path = read_info(src), src / INFO_PATH
    version = info.get("codebase_version")
    if version != V21:
        hint = " (already v3.0: read it as it is)" if version == V30 else (
            " (convert it to v2.1 first with LeRobot's convert_dataset_v20_to_v21)" if version == "v2.0" else "")
        raise UserError(f"{src} is a LeRobot {version} dataset, not {V21}{hint}")
    for key in ("fps", "features"):
        if key not in info:
            raise UserError(f"{path} has no {key!r}")
    if not isinstance(info["features"], dict) or not info["features"]:
        raise UserError(f"{path}: features must be a non-empty object")
    for key, ft in info["features"].items():
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            raise UserError(f"{path}: feature {key!r} needs 'dtype' and 'shape', got {ft!r}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 10_000:
        raise UserError(f"{path}: fps must be a positive number, got {fps!r}")
    return info


def _load_jsonl(src: Path, rel: str) -> list[dict]:
    path = src / rel
    if not path.exists():
        raise UserError(f"{src} is not a complete LeRobot {V21} dataset: {rel} is missing")
    rows = []
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise UserError(f"cannot read {path}: {e}") from e
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as e:
            raise UserError(f"{path}, line {n}: not valid JSON ({e})") from e
        if not isinstance(row, dict):
            raise UserError(f"{path}, line {n}: expected a JSON object, got {type(row).__name__}")
        rows.append(row)
    return rows


def _by_index(rows: list[dict], key: str, path: str) -> dict[int, dict]:
    out = {}
    for row in rows:
        i = row.get(key)
        if isinstance(i, bool) or not isinstance(i, int):
            raise UserError(f"{path}: every line needs an integer {key!r}, got {row!r:.200}")
        if i in out:
            raise UserError(f"{path}: {key} {i} appears twice")
        out[i] = row
    return out


def _load_meta(src: Path, info: dict) -> tuple[list[dict], dict[int, str], dict[int, dict]]:
    episodes = _by_index(_load_jsonl(src, EPISODES_JSONL), "episode_index", EPISODES_JSONL)
    tasks_rows = _by_index(_load_jsonl(src, TASKS_JSONL), "task_index", TASKS_JSONL)
    stats = _by_index(_load_jsonl(src, EPISODES_STATS_JSONL), "episode_index", EPISODES_STATS_JSONL)
    if not episodes:
        raise UserError(f"{src}: {EPISODES_JSONL} lists no episodes")
    n = len(episodes)
    if sorted(episodes) != list(range(n)):  # LeRobot's converter numbers episodes 0..N-1 too
        raise UserError(f"{src}: {EPISODES_JSONL} must list episodes 0..{n - 1}, got {sorted(episodes)[:10]}…")
    if info.get("total_episodes", n) != n:
        raise UserError(f"{src}: info.json says {info['total_episodes']} episodes, {EPISODES_JSONL} lists {n}")
    for i, ep in episodes.items():
        length = ep.get("length")
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise UserError(f"{src}: {EPISODES_JSONL}: episode {i} needs a positive integer 'length', got {length!r}")
        if not isinstance(ep.get("tasks", []), list):
            raise UserError(f"{src}: {EPISODES_JSONL}: episode {i} 'tasks' must be a list")
    missing = [i for i in episodes if i not in stats]
    if missing:
        raise UserError(f"{src}: {EPISODES_STATS_JSONL} has no stats for episode {missing[0]}")
    tasks = {}
    for i, row in tasks_rows.items():
        if not isinstance(row.get("task"), str):
            raise UserError(f"{src}: {TASKS_JSONL}: task {i} needs a 'task' string")
        tasks[i] = row["task"]
    if not tasks:
        raise UserError(f"{src}: {TASKS_JSONL} lists no tasks")
    for i, row in stats.items():
        if not isinstance(row.get("stats"), dict):
            raise UserError(f"{src}: {EPISODES_STATS_JSONL}: episode {i} needs a 'stats' object")
    return [episodes[i] for i in range(n)], tasks, {i: stats[i]["stats"] for i in range(n)}


def _legacy_path(src: Path, info: dict, key: str, default: str, episode: int, video_key: str | None = None) -> Path:
    template = info.get(key) or default
    chunks = int(info.get("chunks_size") or CHUNKS_SIZE)
    try:
        rel = template.format(episode_chunk=episode // chunks, episode_index=episode, video_key=video_key)
    except (KeyError, IndexError, ValueError) as e:
        raise UserError(f"{src}: info.json {key} {template!r} is not a v2.1 path template ({e})") from e
    return src / rel


# --------------------------------------------------------------------------- writing v3.0


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _parquet_mb(path: Path) -> float:
    """LeRobot's measure of an episode file (get_parquet_file_size_in_mb): uncompressed bytes."""
    md = pq.read_metadata(path)
    return sum(md.row_group(r).column(c).total_uncompressed_size
               for r in range(md.num_row_groups) for c in range(md.row_group(r).num_columns)) / 1024**2


def _target_schema(source: pa.Schema, features: dict) -> pa.Schema:
    """The first episode file's columns, in its order, with the types (and `huggingface` schema metadata)
    resvla's writer gives the features: vectors `fixed_size_list` (v2.1 files written through pandas hold
    `list<float>`), scalars plain, images PNG structs. A column whose feature has no such type (a
    multi-dimensional array, an undeclared column) keeps its type, and then no metadata is written."""
    fields, hf = [], {}
    for f in source:
        ft = features.get(f.name)
        try:
            target = arrow_type(ft) if ft is not None and ft["dtype"] != "video" else None
        except (UserError, TypeError, ValueError):
            target = None
        if target is None:
            fields.append(f)
            hf = None
        else:
            fields.append(pa.field(f.name, target))
            if hf is not None:
                hf[f.name] = hf_feature(ft)
    meta = {"huggingface": json.dumps({"info": {"features": hf}})} if hf else None
    return pa.schema(fields, metadata=meta)


def _convert_data(src: Path, dst: Path, info: dict, episodes: list[dict], size_mb: float,
                  chunks_size: int, progress: bool) -> tuple[list[dict], dict[str, list[np.ndarray]]]:
    """Join the episode parquet files; return each episode's data/* and dataset_*_index fields, and the
    numeric columns (for the exact quantiles)."""
    numeric = [k for k, ft in info["features"].items() if ft["dtype"] in NUMERIC]
    columns: dict[str, list[np.ndarray]] = {k: [] for k in numeric}
    rows: list[dict] = []
    chunk = file = 0
    file_mb = 0.0
    writer: pq.ParquetWriter | None = None
    schema: pa.Schema | None = None
    total = 0
    try:
        for ep in tqdm(episodes, desc="data", unit="episode", disable=None if progress else True, leave=False):
            e = ep["episode_index"]
            path = _legacy_path(src, info, "data_path", LEGACY_DATA_PATH, e)
            if not path.exists():
                raise UserError(f"{src} is incomplete: {path.relative_to(src)} (episode {e}) is missing")
            try:
                mb = _parquet_mb(path)
                table = pq.read_table(path)
            except (OSError, pa.ArrowException) as err:
                raise UserError(f"{path.relative_to(src)} is not a readable parquet file: {err}") from err
            if table.num_rows != ep["length"]:
                raise UserError(f"{src}: {path.relative_to(src)} holds {table.num_rows} frames, "
                                f"{EPISODES_JSONL} says episode {e} has {ep['length']}")
            for k in info["features"]:
                if info["features"][k]["dtype"] != "video" and k not in table.column_names:
                    raise UserError(f"{src}: {path.relative_to(src)} has no column {k!r} (declared in {INFO_PATH})")
            if "episode_index" in table.column_names:
                found = np.unique(table["episode_index"].to_numpy())
                if found.tolist() != [e]:
                    raise UserError(f"{src}: {path.relative_to(src)} holds episode_index {found.tolist()[:5]}, not {e}")
            if writer is not None and file_mb + mb >= size_mb:  # LeRobot: start a new file before this one
                writer.close()
                writer = None
                chunk, file = _next_file(chunk, file, chunks_size)
                file_mb = 0.0
            if schema is None:
                schema = _target_schema(table.schema, info["features"])
            try:
                table = table.select(schema.names).cast(schema)
            except (KeyError, pa.ArrowException) as err:
                raise UserError(f"{src}: {path.relative_to(src)}: its columns do not match info.json's features "
                                f"or the first episode's file ({type(err).__name__}: {err})") from err
            if writer is None:
                out = dst / DATA_PATH.format(chunk_index=chunk, file_index=file)
                out.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(out, schema, compression="snappy", use_dictionary=True)
            writer.write_table(table)  # one row group per episode, as resvla's writer
            for k in numeric:
                col = table[k].combine_chunks()
                t = col.type
                if pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
                    values = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)
                else:
                    values = col.to_numpy(zero_copy_only=False)
                columns[k].append(values)
            rows.append({"episode_index": e, "data/chunk_index": chunk, "data/file_index": file,
                         "dataset_from_index": total, "dataset_to_index": total + table.num_rows})
            file_mb += mb
            total += table.num_rows
    finally:
        if writer is not None:
            writer.close()
    return rows, columns


def _probe_video(path: Path, length: int, fps: float) -> tuple[int, float]:
    """(whole frames, duration in s) of an mp4, read without decoding. The frames are the video packets the
    file holds (PyAV: a packet the file cuts short is flagged corrupt and not counted; without PyAV the
    ffmpeg binary's stream-copy count, which sees missing packets but not a half-written last one): a
    truncated mp4 keeps its index, and with it the duration it was meant to have. The duration is the
    stream's (what LeRobot's converter reads with PyAV), length / fps without PyAV."""
    try:
        import av
    except ImportError:
        try:
            report = run_ffmpeg(["-i", str(path), "-map", "0:v:0", "-c", "copy", "-f", "null", "-",
                                  "-progress", "pipe:1"]).decode(errors="replace")
        except RuntimeError as e:
            last = str(e).strip().splitlines()[-1] if str(e).strip() else "ffmpeg failed"
            raise UserError(f"cannot read video {path}: {last}") from e
        counts = [int(line[6:]) for line in report.splitlines() if line.startswith("frame=") and line[6:].isdigit()]
        return (counts[-1] if counts else 0), length / fps
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise UserError(f"{path} has no video stream")
            stream = container.streams.video[0]
            frames = sum(1 for packet in container.demux(stream) if packet.size and not packet.is_corrupt)
            if stream.duration is not None:
                return frames, float(stream.duration * stream.time_base)
            if container.duration is not None:
                return frames, float(container.duration / av.time_base)
    except av.FFmpegError as e:
        raise UserError(f"cannot open video {path}: {e}") from e
    return frames, length / fps


def _convert_videos(src: Path, dst: Path, info: dict, episodes: list[dict], size_mb: float,
                    chunks_size: int, progress: bool) -> list[dict]:
    keys = sorted(k for k, ft in info["features"].items() if ft["dtype"] == "video")
    rows: list[dict] = [{} for _ in episodes]
    fps = float(info["fps"])
    for k in keys:
        parts = []
        for ep in episodes:
            path = _legacy_path(src, info, "video_path", LEGACY_VIDEO_PATH, ep["episode_index"], k)
            if not path.exists():
                raise UserError(f"{src} is incomplete: {path.relative_to(src)} (episode {ep['episode_index']}, "
                                f"camera {k}) is missing")
            frames, duration = _probe_video(path, ep["length"], fps)
            if frames != ep["length"]:  # checked before anything is joined: a short video is never written
                raise UserError(f"{src}: {path.relative_to(src)} (episode {ep['episode_index']}, camera {k}) holds "
                                f"{frames} whole frames, {EPISODES_JSONL} says the episode has {ep['length']}; the "
                                "file is truncated or belongs to another episode (nothing was written)")
            parts.append((path, path.stat().st_size / 1024**2, duration))
        groups: list[list[int]] = []
        size = 0.0
        for i, (_, mb, _) in enumerate(parts):
            if not groups or size + mb >= size_mb:
                groups.append([])
                size = 0.0
            groups[-1].append(i)
            size += mb
        chunk = file = 0
        for g, group in enumerate(tqdm(groups, desc=k, unit="file", disable=None if progress else True, leave=False)):
            if g:
                chunk, file = _next_file(chunk, file, chunks_size)
            out = dst / VIDEO_PATH.format(video_key=k, chunk_index=chunk, file_index=file)
            try:
                concat_videos([parts[i][0] for i in group], out)
            except RuntimeError as e:  # ffmpeg's message, last line
                last = str(e).strip().splitlines()[-1] if str(e).strip() else "ffmpeg failed"
                raise UserError(f"cannot join the mp4s of {k} (episodes {group[0]}–{group[-1]}): {last}") from e
            t = 0.0
            for i in group:
                rows[i].update({f"videos/{k}/chunk_index": chunk, f"videos/{k}/file_index": file,
                                f"videos/{k}/from_timestamp": t, f"videos/{k}/to_timestamp": t + parts[i][2]})
                t += parts[i][2]
    return rows


def _stat_array(name: str, value) -> np.ndarray:
    return np.asarray(value, dtype=np.int64 if name == "count" else np.float64)


def _episode_stats(src: Path, e: int, stats: dict) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for feature, s in stats.items():
        if not isinstance(s, dict):
            raise UserError(f"{src}: {EPISODES_STATS_JSONL}: episode {e}, {feature!r}: expected an object of stats")
        try:
            out[feature] = {name: _stat_array(name, v) for name, v in s.items()}
        except (TypeError, ValueError) as err:
            raise UserError(f"{src}: {EPISODES_STATS_JSONL}: episode {e}, {feature!r}: not numbers ({err})") from err
    return out


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's `aggregate_stats`: min of mins, max of maxes, count-weighted mean, pooled variance
    (each episode's variance plus its mean's squared distance from the total mean), summed count."""
    out = {}
    for key in dict.fromkeys(k for s in per_episode for k in s):
        eps = [s[key] for s in per_episode if key in s]
        if not all(all(n in e for n in ("min", "max", "mean", "std", "count")) for e in eps):
            continue
        means = np.stack([e["mean"] for e in eps])
        variances = np.stack([e["std"] ** 2 for e in eps])
        counts = np.stack([e["count"] for e in eps]).astype(np.float64)
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, -1)
        mean = (means * counts).sum(axis=0) / total
        var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
        out[key] = {"min": np.min(np.stack([e["min"] for e in eps]), axis=0),
                    "max": np.max(np.stack([e["max"] for e in eps]), axis=0),
                    "mean": mean, "std": np.sqrt(var),
                    "count": np.stack([e["count"] for e in eps]).sum(axis=0)}
    return out


def _convert_info(info: dict, data_mb: float, video_mb: float, n_episodes: int, n_frames: int, n_tasks: int) -> dict:
    old = dict(info)
    for key in ("total_chunks", "total_videos"):
        old.pop(key, None)
    old["codebase_version"] = V30
    old["fps"] = int(old["fps"])
    old["total_episodes"], old["total_frames"], old["total_tasks"] = n_episodes, n_frames, n_tasks
    old["chunks_size"] = int(old.get("chunks_size") or CHUNKS_SIZE)
    old["data_files_size_in_mb"], old["video_files_size_in_mb"] = data_mb, video_mb
    old["data_path"] = DATA_PATH
    has_video = any(ft["dtype"] == "video" for ft in info["features"].values())
    old["video_path"] = VIDEO_PATH if (info.get("video_path") is not None or has_video) else None
    old.setdefault("robot_type", None)
    old.setdefault("splits", {"train": f"0:{n_episodes}"})
    features = {}
    for key, ft in info["features"].items():
        ft = dict(ft)
        if ft["dtype"] != "video":  # video features keep their video info (fps there)
            ft["fps"] = old["fps"]
        features[key] = ft
    old["features"] = features
    return {**{k: old[k] for k in INFO_ORDER if k in old}, **{k: v for k, v in old.items() if k not in INFO_ORDER}}


def _check_dst(src: Path, dst: Path) -> None:
    if dst.exists():
        if not dst.is_dir():
            raise UserError(f"{dst} exists and is not a folder; give a new folder for the v3.0 dataset")
        if any(dst.iterdir()):
            raise UserError(f"{dst} is not empty; give a new (or empty) folder for the v3.0 dataset")
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise UserError(f"{dst} is inside the source dataset {src}; write the v3.0 dataset elsewhere")


def convert(src, dst, data_file_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
            video_file_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB, progress: bool = True) -> Path:
    """Write the LeRobot v3.0 dataset `dst` holding the v2.1 dataset `src` (left untouched)."""
    src, dst = Path(src), Path(dst)
    info = _load_info(src)
    _check_dst(src, dst)
    for name, value in (("data_file_size_in_mb", data_file_size_in_mb), ("video_file_size_in_mb", video_file_size_in_mb)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise UserError(f"{name} must be a positive number, got {value!r}")
    episodes, tasks, ep_stats = _load_meta(src, info)
    chunks_size = int(info.get("chunks_size") or CHUNKS_SIZE)

    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.parent / f".{dst.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        df = pd.DataFrame({"task_index": list(tasks)}, index=pd.Index(list(tasks.values()), name="task", dtype=object))
        df.columns = pd.Index(df.columns, dtype=object)  # what pandas 2 (LeRobot's) writes; see writer.py
        (tmp / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
        df.to_parquet(tmp / TASKS_PATH)

        data_rows, columns = _convert_data(src, tmp, info, episodes, data_file_size_in_mb, chunks_size, progress)
        video_rows = _convert_videos(src, tmp, info, episodes, video_file_size_in_mb, chunks_size, progress)
        per_episode = [_episode_stats(src, i, ep_stats[i]) for i in range(len(episodes))]

        rows = []
        for ep, data, video, s in zip(episodes, data_rows, video_rows, per_episode):
            row = {**data, **video, **ep}
            for feature, values in s.items():
                for name, v in values.items():
                    row[f"stats/{feature}/{name}"] = v.tolist()
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
        try:
            table = pa.Table.from_pylist(rows)
        except pa.ArrowException as e:
            raise UserError(f"{src}: the entries of {EPISODES_JSONL} / {EPISODES_STATS_JSONL} differ in type "
                            f"between episodes: {e}") from e
        path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")

        try:
            stats = aggregate_stats(per_episode)
        except ValueError as e:
            raise UserError(f"{src}: {EPISODES_STATS_JSONL}: stats of different shapes across episodes ({e})") from e
        for k, parts in columns.items():  # exact quantiles of the numeric features (v2.1 has none)
            if k in stats and parts:
                exact = st.vector_stats(np.concatenate(parts))
                if exact["mean"].size == np.size(stats[k]["mean"]):
                    stats[k].update({q: exact[q].reshape(np.shape(stats[k]["mean"])) for q in st.QUANTILE_KEYS})
        stats = {f: {k: s[k] for k in (*st.STAT_KEYS, *s) if k in s} for f, s in stats.items()}
        write_json(st.to_json(stats), tmp / STATS_PATH)

        n_frames = data_rows[-1]["dataset_to_index"]
        if info.get("total_frames", n_frames) != n_frames:
            raise UserError(f"{src}: info.json says {info['total_frames']} frames, the episode files hold {n_frames}")
        write_json(_convert_info(info, data_file_size_in_mb, video_file_size_in_mb, len(episodes), n_frames,
                                  len(tasks)), tmp / INFO_PATH)
        if dst.exists():
            dst.rmdir()  # empty (checked above)
        os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dst


# --------------------------------------------------------------------------- CLI (`resvla convert-v21`)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Convert a LeRobot v2.1 dataset (one parquet / mp4 per episode, meta/*.jsonl) into a "
                          "LeRobotDataset v3.0 by LeRobot's own rules (convert_dataset_v21_to_v30), offline: "
                          "episodes joined into bigger files, videos by stream copy (no re-encoding). The source "
                          "is left as it is.")
    parser.add_argument("src_dir", metavar="SRC", help="the v2.1 dataset folder (holding meta/info.json), or a hub id org/name")
    parser.add_argument("--out", required=True, help="dataset folder to create (must not exist, or be empty)")
    parser.add_argument("--data-file-size-in-mb", type=float, default=DATA_FILES_SIZE_IN_MB,
                        help=f"start a new data file past this size (default {DATA_FILES_SIZE_IN_MB}, as LeRobot)")
    parser.add_argument("--video-file-size-in-mb", type=float, default=VIDEO_FILES_SIZE_IN_MB,
                        help=f"start a new mp4 past this size (default {VIDEO_FILES_SIZE_IN_MB}, as LeRobot)")
    parser.add_argument("--no-progress", action="store_true", help="print nothing but errors")


def run(args) -> int:
    from resvla.policy.hub import local_path  # SRC may be a hub dataset id, resolved as everywhere

    out = convert(local_path(args.src_dir, repo_type="dataset"), args.out, args.data_file_size_in_mb, args.video_file_size_in_mb,
                  progress=not args.no_progress)
    if not args.no_progress:
        info = json.loads((out / INFO_PATH).read_text())
        print(f"wrote {out}: LeRobot v3.0, {info['total_episodes']} episodes, {info['total_frames']} frames")
    return 0
