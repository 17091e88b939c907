"""Atomic artifact writing: a half-written file never carries its final name. A stage record
lists the stage's other outputs with their content digests ("outputs"): a record whose outputs
are missing or changed is not current (the stage makes them again), and a later stage reading
them refuses damaged ones (``check_outputs``)."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import secrets
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

# The file formats' schema names (design.md): each record says which format it is.
SCENE_SCHEMA = "vpsim.scene/1"
PLAN_SCHEMA = "vpsim.plan/1"
CAPTURES_SCHEMA = "vpsim.captures/1"
RECON_SCHEMA = "vpsim.recon/1"
METRICS_SCHEMA = "vpsim.metrics/1"


def atomic_write(path: Path, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Write through ``write(fileobj)`` into a temporary file beside ``path``, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _temporary(path)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _temporary(path: Path) -> tuple[int, str]:
    """A new file ``.NAME.XXXXXXXX.part`` beside ``path``, open for writing: (fd, its path).
    Created with mode 0666 so that the process's umask applies, as to any ordinary file
    (mkstemp would make it 0600; reading the umask would mean setting it)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(4)}.part")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path}")


def write_bytes(path: Path, data: bytes) -> Path:
    return atomic_write(path, lambda handle: handle.write(data))


def write_json(path: Path, obj: Any) -> Path:
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    return atomic_write(path, lambda handle: np.savez_compressed(handle, **arrays))


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and paths (recursively) into plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return obj.as_posix()
    return obj


def settings_hash(*parts: Any) -> str:
    """A stable content hash of settings (JSON-able values) and input files (Paths): a file by
    its bytes (a stage record, a .json file, by its content less how long it took:
    WALL_CLOCK_KEYS), a Path that is not a file by a 'missing' marker alone (not by its text,
    which would tie the hash to the working directory), every part tagged with its kind."""
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, Path):
            if part.is_file():
                digest.update(b"\0file\0" + _content(part))
            else:
                digest.update(b"\0missing\0")
        else:
            digest.update(b"\0value\0"
                          + json.dumps(to_jsonable(part), sort_keys=True).encode("utf-8"))
    return digest.hexdigest()[:16]


#: keys of stage records that say how long something took on this machine, not what it made
#: (a capture's simulated "time_s" goes too: no stage downstream reads it)
WALL_CLOCK_KEYS = frozenset({"timings_s", "cpu_s", "times_s", "time_s", "wall_time_s",
                             "realtime_factor", "simulation_realtime_factor",
                             "simulation_wall_s", "render_wall_s", "visibility_pairs_per_s"})


def without_wall_clock(obj: Any) -> Any:
    """A JSON value (recursively) less its WALL_CLOCK_KEYS: what a record says it made."""
    if isinstance(obj, dict):
        return {k: without_wall_clock(v) for k, v in obj.items() if k not in WALL_CLOCK_KEYS}
    if isinstance(obj, list):
        return [without_wall_clock(v) for v in obj]
    return obj


def _content(path: Path) -> bytes:
    """The bytes of ``path`` to hash: a JSON file re-serialised without WALL_CLOCK_KEYS (a stage
    rerun that made the same record then changes no downstream hash); any other file as is."""
    data = path.read_bytes()
    if path.suffix.lower() != ".json":
        return data
    try:
        value = json.loads(data)
    except ValueError:
        return data
    return json.dumps(without_wall_clock(value), sort_keys=True).encode("utf-8")


def file_digest(path: Path) -> str:
    """The content digest of a file (BLAKE2b, 128 bits, hex)."""
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def output_digests(folder: Path, paths: Iterable[Path]) -> dict[str, str]:
    """A record's "outputs": {path relative to ``folder`` (POSIX): content digest} of the
    files ``paths`` (a folder stands for every file under it), sorted by path."""
    folder = Path(folder)
    files = []
    for path in map(Path, paths):
        files += sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return {relative_path(p, folder): file_digest(p)
            for p in sorted(files, key=lambda p: relative_path(p, folder))}


def damaged_outputs(json_path: Path, record: dict) -> dict[str, str]:
    """The outputs ``record`` (read from ``json_path``) lists that are not as they were when
    it was written: {name: "missing" or "changed"}."""
    listed = record.get("outputs") or {}
    if not isinstance(listed, dict):
        return {"outputs": "changed"}
    damaged = {}
    for name, digest in listed.items():
        try:
            if file_digest(Path(json_path).parent / name) != digest:
                damaged[name] = "changed"
        except FileNotFoundError:
            damaged[name] = "missing"
        except OSError:
            damaged[name] = "changed"
    return damaged


def check_outputs(json_path: Path, record: dict, missing_ok: bool = False) -> None:
    """Raise InputError naming the first output of ``record`` that changed since the record
    was written (or is missing, unless ``missing_ok``: the caller names missing ones)."""
    from vpsim.core.errors import InputError

    damaged = {name: how for name, how in damaged_outputs(json_path, record).items()
               if not (missing_ok and how == "missing")}
    if damaged:
        name, how = next(iter(damaged.items()))
        more = f" (and {len(damaged) - 1} more)" if len(damaged) > 1 else ""
        said = "is missing" if how == "missing" else "is damaged or changed"
        raise InputError(f"{said} since {Path(json_path).name} was written{more}: make it "
                         f"again with the stage that wrote it", Path(json_path).parent / name)


def current_record(json_path: Path, schema: str, input_hash: str) -> dict | None:
    """The JSON record at ``json_path`` when it has this schema and input hash and the outputs
    it lists are intact, else None: a stage whose record is current can be skipped."""
    try:
        record = json.loads(Path(json_path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("schema") != schema or \
            record.get("input_hash") != input_hash:
        return None
    damaged = damaged_outputs(json_path, record)
    if damaged:
        log.warning("%s: %d of its outputs are missing or changed (%s): making them again",
                    json_path, len(damaged), ", ".join(list(damaged)[:5]))
        return None
    return record


def plan_json_path(target: str | Path) -> Path:
    """The plan.json a command is pointed at: the file itself, ``TARGET/plan.json`` or
    ``TARGET/plan/plan.json`` (a ``vpsim run`` folder); a folder with neither is taken as
    ``TARGET/plan.json`` (the reader then says it is missing), except a scene folder, which
    raises InputError (it has no camera)."""
    from vpsim.core.errors import InputError

    path = Path(target)
    if not path.is_dir():
        return path
    for candidate in (path / "plan.json", path / "plan" / "plan.json"):
        if candidate.is_file():
            return candidate
    if (path / "scene.json").is_file():
        raise InputError("a scene folder has no camera: give the plan folder (plan.json) made "
                         "on this scene", path)
    return path / "plan.json"


def relative_path(path: Path, start: Path) -> str:
    """``path`` relative to the folder ``start``, POSIX style (how JSON files name files)."""
    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()


def read_input(path: Path, what: str) -> bytes:
    """The bytes of an input file; a missing or unreadable one raises InputError naming it
    (``what`` says what the file should have been, e.g. "the mission file")."""
    from vpsim.core.errors import InputError

    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError as exc:
        raise InputError("no such file", path) from exc
    except OSError as exc:
        raise InputError(f"cannot read {what} ({exc.strerror})", path) from exc


def read_record(path: Path, schema: str | None = None, missing: str = "no such file") -> dict:
    """A stage's JSON record (a JSON object, of ``schema`` when given); anything else raises
    InputError naming the file: ``missing`` when it does not exist."""
    from vpsim.core.errors import InputError

    path = Path(path)
    expected = f"expected {_RECORDS.get(schema, 'a JSON record')}"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError(missing, path) from exc
    except (OSError, ValueError) as exc:
        raise InputError(f"{expected}, got {_kind_of_file(path, exc)}", path) from exc
    if not isinstance(record, dict):
        raise InputError(f"{expected}, got JSON that is not an object", path)
    if schema is not None and record.get("schema") != schema:
        got = _RECORDS.get(record.get("schema"))
        raise InputError(f"{expected}, got {got}" if got else
                         f"{expected}, got schema {record.get('schema')!r}", path)
    return record


#: what each record is, for messages
_RECORDS = {
    SCENE_SCHEMA: "a scene.json (a folder the scene stage wrote)",
    PLAN_SCHEMA: "a plan.json (from vpsim plan; or its folder, or a vpsim run folder)",
    CAPTURES_SCHEMA: "a flight's captures.json (a folder vpsim fly or vpsim sitl wrote)",
    RECON_SCHEMA: "a reconstruction's summary.json (a folder vpsim reconstruct wrote)",
    METRICS_SCHEMA: "an evaluation's metrics.json",
}
_MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")


def _kind_of_file(path: Path, exc: Exception) -> str:
    """What an unreadable record file looks like it is, with what to do about it."""
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return "a scene file (run vpsim plan or vpsim run on it first)"
    if suffix in _MESH_SUFFIXES:
        return "a mesh file (run vpsim plan or vpsim run on it first)"
    if suffix in (".plan", ".waypoints", ".txt"):
        return "what looks like a mission file (vpsim mission import makes a plan of it)"
    text = " ".join(str(exc).split())[:120]
    return f"a file that is not JSON ({text})"


def summary_stats(values) -> dict:
    """{median, p90, max} of a sequence of numbers (all None when it is empty)."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"median": None, "p90": None, "max": None}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max())}
