"""Everything the project writes: plain data only, written atomically, read back with checks.

* Results folders hold `config.json` (what ran) and `metrics.npz` (arrays with a leading seed axis), written last.
* Checkpoints (a run's whole state while it runs) and development snapshots (the agent at one step, which the task
  phase reads) are npz files whose entry `__meta__` is a JSON document naming the file's kind and format version.
* Nothing is ever pickled: npz files are read with `allow_pickle=False`, JSON with `json`, and Python structures
  (dicts with tuple keys, lists, dataclasses of a given list of types) go through `encode`/`decode`, which only
  ever builds the types the caller allows. A results folder someone hands you cannot run code when read.

A file that is missing, truncated, corrupted, of another kind or of a newer format raises `FileFormatError`, which
names the file and what is wrong with it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

METRICS_FILE = "metrics.npz"
CONFIG_FILE = "config.json"
META_KEY = "__meta__"
FORMAT = "imrl-jax"


class FileFormatError(ValueError):
    """A file that cannot be used: missing, unreadable, of another kind or format version, or not matching the run
    that reads it. The message names the file."""


# ----------------------------------------------------------------------------------------------- atomic writes
def _atomic_write(path: Path, write) -> None:
    """Write through a temporary file in the same folder and rename it into place: a killed run never leaves a
    half-written file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike, obj: Any) -> None:
    blob = json.dumps(obj, indent=2, sort_keys=True, default=str).encode()
    _atomic_write(Path(path), lambda fh: fh.write(blob))


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileFormatError(f"{path}: file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FileFormatError(f"{path}: not a valid JSON file ({e}); delete it or restore it") from None


def _plain_arrays(arrays: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in out.items():
        if v.dtype == object:
            raise TypeError(f"array {k!r} has dtype object; files hold plain numeric data only")
    return out


def write_npz(path: str | os.PathLike, arrays: Mapping[str, Any]) -> None:
    arrays = _plain_arrays(arrays)
    _atomic_write(Path(path), lambda fh: np.savez_compressed(fh, **arrays))


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All arrays of an npz file (never unpickling); FileFormatError names the file when it cannot be read."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise FileFormatError(f"{path}: a single .npy array, not an npz archive")
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise FileFormatError(f"{path}: file not found") from None
    except FileFormatError:
        raise
    except ValueError as e:  # numpy's answer to a pickled array or a file that is no npy/npz at all
        raise FileFormatError(f"{path}: not a plain npz file ({e}); it is never unpickled") from None
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as e:
        raise FileFormatError(f"{path}: truncated or corrupted npz file ({type(e).__name__}: {e}); delete it or "
                              "write it again") from None


# ----------------------------------------------------------------------------------------------- plain structures
def encode(obj: Any, arrays: dict[str, np.ndarray] | None = None, prefix: str = "a") -> tuple[Any, dict]:
    """A JSON document and arrays for `obj`: nested dicts (any keys of the kinds below), lists, tuples, None, bool,
    int, float, str, numpy/JAX arrays and scalars (kept as arrays, so their dtype survives) and dataclass instances
    (recorded by class name; `decode` rebuilds only the classes it is given). Returns (document, arrays)."""
    arrays = {} if arrays is None else arrays

    def enc(x):
        if x is None or isinstance(x, bool | str):
            return x
        if isinstance(x, int | float):
            return x  # JSON keeps a Python float exactly (repr round-trips)
        if isinstance(x, np.ndarray | np.generic | jax.Array):
            key = f"{prefix}{len(arrays)}"
            arrays[key] = np.asarray(x)
            if arrays[key].dtype == object:
                raise TypeError("arrays of dtype object cannot be saved")
            return {"__scalar__" if isinstance(x, np.generic) else "__array__": key}
        if isinstance(x, tuple):
            return {"__tuple__": [enc(v) for v in x]}
        if isinstance(x, list):
            return [enc(v) for v in x]
        if isinstance(x, dict):
            if all(isinstance(k, str) for k in x):
                return {"__dict__": {k: enc(v) for k, v in x.items()}}
            return {"__items__": [[enc(k), enc(v)] for k, v in x.items()]}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            fields = {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}
            return {"__dataclass__": type(x).__name__, "fields": fields}
        raise TypeError(f"cannot save a {type(x).__name__} as plain data")

    return enc(obj), arrays


def decode(doc: Any, arrays: Mapping[str, np.ndarray], classes: Mapping[str, type] = (), name: str = "file") -> Any:
    """Inverse of `encode`. classes: {class name: class} of the dataclasses the document may hold; any other name is
    refused, so decoding never builds a type the caller did not name."""
    classes = dict(classes)

    def dec(x):
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        for tag in ("__array__", "__scalar__"):
            if tag in x:
                if x[tag] not in arrays:
                    raise FileFormatError(f"{name}: array {x[tag]!r} is missing")
                return arrays[x[tag]][()] if tag == "__scalar__" else arrays[x[tag]]
        if "__tuple__" in x:
            return tuple(dec(v) for v in x["__tuple__"])
        if "__dict__" in x:
            return {k: dec(v) for k, v in x["__dict__"].items()}
        if "__items__" in x:
            return {_hashable(dec(k)): dec(v) for k, v in x["__items__"]}
        if "__dataclass__" in x:
            cls = classes.get(x["__dataclass__"])
            if cls is None:
                raise FileFormatError(f"{name}: holds a {x['__dataclass__']!r}, which this reader does not accept")
            return cls(**{k: dec(v) for k, v in x["fields"].items()})
        raise FileFormatError(f"{name}: unknown entry {sorted(x)[:3]}")

    return dec(doc)


def _hashable(k):
    if isinstance(k, np.ndarray):
        return k.item()
    return k


def tree_arrays(tree: Any) -> dict[str, np.ndarray]:
    """A pytree's leaves as host arrays keyed by their path (`jax.tree_util.keystr`)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.device_get(leaves)}


def tree_from_arrays(template: Any, arrays: Mapping[str, np.ndarray], name: str = "file") -> Any:
    """`template`'s pytree with its leaves read from `arrays` (as `tree_arrays` wrote them, as numpy arrays); the
    paths, shapes and dtypes must match the template's, else FileFormatError names what differs."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    want = {jax.tree_util.keystr(p): x for p, x in paths}
    missing, extra = sorted(set(want) - set(arrays)), sorted(set(arrays) - set(want))
    if missing or extra:
        raise FileFormatError(f"{name}: its state does not fit this run (missing {missing[:4]}, unexpected "
                              f"{extra[:4]}); delete it or use another output folder")
    leaves = []
    for key, x in want.items():
        a = arrays[key]
        if np.shape(a) != np.shape(x) or np.asarray(a).dtype != np.asarray(x).dtype:
            raise FileFormatError(f"{name}: {key} has shape {np.shape(a)} {np.asarray(a).dtype}, this run has "
                                  f"{np.shape(x)} {np.asarray(x).dtype}; delete it or use another output folder")
        leaves.append(a)
    return jax.tree_util.tree_unflatten(treedef, leaves)


# ----------------------------------------------------------------------------------------------- typed files
def _meta_array(meta: dict) -> np.ndarray:
    return np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)


def write_typed(path: str | os.PathLike, kind: str, version: int, meta: Any, arrays: Mapping[str, Any]) -> None:
    """An npz of `arrays` plus `__meta__`: {"format", "kind", "version", "meta"} as JSON (meta: JSON data)."""
    arrays = _plain_arrays(arrays)
    if META_KEY in arrays:
        raise ValueError(f"{META_KEY!r} is reserved")
    arrays[META_KEY] = _meta_array({"format": FORMAT, "kind": kind, "version": int(version), "meta": meta})
    _atomic_write(Path(path), lambda fh: np.savez_compressed(fh, **arrays))


def read_typed(path: str | os.PathLike, kind: str, version: int) -> tuple[Any, dict[str, np.ndarray]]:
    """(meta, arrays) of a file `write_typed` wrote with this kind and at most this version."""
    path = Path(path)
    arrays = read_npz(path)
    if META_KEY not in arrays:
        raise FileFormatError(f"{path}: not a {kind} file of {FORMAT} (no {META_KEY} entry)")
    head = _read_meta(path, arrays.pop(META_KEY))
    if head.get("format") != FORMAT or head.get("kind") != kind:
        raise FileFormatError(f"{path}: a {head.get('format')!r} {head.get('kind')!r} file, not a {FORMAT} {kind}")
    if not isinstance(head.get("version"), int) or head["version"] > version:
        raise FileFormatError(f"{path}: {kind} format version {head.get('version')!r}; this code reads up to "
                              f"{version} (written by a newer imrl-jax?)")
    return head.get("meta"), arrays


def _read_meta(path: Path, raw: np.ndarray) -> dict:
    try:
        head = json.loads(np.asarray(raw, np.uint8).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
        raise FileFormatError(f"{path}: its {META_KEY} entry is not valid JSON ({e})") from None
    if not isinstance(head, dict):
        raise FileFormatError(f"{path}: its {META_KEY} entry is not a JSON object")
    return head


# ----------------------------------------------------------------------------------------------- checkpoints
CHECKPOINT_KIND, CHECKPOINT_VERSION = "checkpoint", 1


def write_checkpoint(path: str | os.PathLike, signature: Any, state: Any, tree: Any = None) -> None:
    """A run's state while it runs. signature: JSON data naming the run (a resume must match it); state: plain
    data (`encode`); tree: an optional pytree (device state) saved by leaf path (`tree_arrays`)."""
    doc, arrays = encode(state)
    tree_part = {} if tree is None else {f"tree{k}": v for k, v in tree_arrays(tree).items()}
    write_typed(path, CHECKPOINT_KIND, CHECKPOINT_VERSION, {"signature": signature, "state": doc},
                {**arrays, **tree_part})


def read_checkpoint(path: str | os.PathLike, signature: Any, template: Any = None,
                    classes: Mapping[str, type] = ()) -> tuple[Any, Any]:
    """(state, tree) of a checkpoint that `write_checkpoint` wrote for this `signature` (None: any signature, for a
    reader that only lists what a checkpoint holds). tree is rebuilt on `template`, a pytree or a function of the
    decoded state that returns one (None: no tree). Another run's checkpoint raises FileFormatError."""
    path = Path(path)
    meta, arrays = read_typed(path, CHECKPOINT_KIND, CHECKPOINT_VERSION)
    if not isinstance(meta, dict) or "signature" not in meta or "state" not in meta:
        raise FileFormatError(f"{path}: checkpoint without signature or state")
    if signature is not None and meta["signature"] != json.loads(json.dumps(signature, default=str,
                                                                            sort_keys=True)):
        raise FileFormatError(f"{path} belongs to another run (its config, seeds or settings differ from this "
                              "one); delete it or use another output folder")
    tree_part = {k[4:]: v for k, v in arrays.items() if k.startswith("tree")}
    plain = {k: v for k, v in arrays.items() if not k.startswith("tree")}
    state = decode(meta["state"], plain, classes, str(path))
    if callable(template):
        template = template(state)
    tree = None if template is None else tree_from_arrays(template, tree_part, str(path))
    return state, tree


# ----------------------------------------------------------------------------------------------- snapshots
SNAPSHOT_KIND, SNAPSHOT_VERSION = "development_snapshot", 1
TABLE_FIELDS = ("nodes", "node_cluster", "node_valid", "option_src", "option_dst", "option_valid")
# What the task phase reads (a snapshot of the developmental period also has the top level, the graphs and more).
SNAPSHOT_KEYS = ("option_w", "option_offsets", *(f"table/{f}" for f in TABLE_FIELDS))


class Snapshot(Mapping):
    """A development snapshot: the agent of every seed at one step (what the task phase starts from), read-only.

    Entries (leading axis = seed): option_w (S, O, n_actions, tilings, tiles) option values, option_offsets
    (S, O, tilings, d), top_w / top_offsets the top level's, table/<field> the skill table (nodes (S, N, d) scaled,
    node_cluster, node_valid, option_src, option_dst, option_valid), and per seed i: ifige/i/<field> the graph,
    labels/i the last partition's cluster per node, slots/i (k, 3) the (source, target, slot) map."""

    def __init__(self, arrays: Mapping[str, np.ndarray], step: int | None = None, version: int = SNAPSHOT_VERSION,
                 name: str = "snapshot"):
        self._arrays = dict(arrays)
        self.step, self.version, self.name = step, version, name
        missing = [k for k in SNAPSHOT_KEYS if k not in self._arrays]
        if missing:
            raise FileFormatError(f"{name}: not a development snapshot (lacks {missing})")
        n = {k: self._arrays[k].shape[0] if self._arrays[k].ndim else None for k in SNAPSHOT_KEYS}
        if len(set(n.values())) != 1 or None in n.values():
            raise FileFormatError(f"{name}: entries disagree on the number of seeds: {n}")

    @property
    def n_seeds(self) -> int:
        return int(self._arrays["option_w"].shape[0])

    def __getitem__(self, key: str) -> np.ndarray:
        return self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    def __repr__(self) -> str:
        return f"Snapshot({self.name!r}, step={self.step}, seeds={self.n_seeds})"


def save_snapshot(path: str | os.PathLike, arrays: Mapping[str, Any], step: int | None = None) -> None:
    """Write a development snapshot (entries as `Snapshot` documents them), checked before it is written."""
    Snapshot({k: np.asarray(v) for k, v in arrays.items()}, step, name=str(path))
    write_typed(path, SNAPSHOT_KIND, SNAPSHOT_VERSION, {"step": step}, arrays)


def load_snapshot(path: str | os.PathLike) -> Snapshot:
    """Read a development snapshot; a missing, corrupted or foreign file raises FileFormatError naming it. A file
    without `__meta__` but with every entry is read as format version 0 (snapshots written before versioning)."""
    path = Path(path)
    arrays = read_npz(path)
    if META_KEY not in arrays:
        return Snapshot(arrays, None, 0, str(path))
    meta, arrays = read_typed(path, SNAPSHOT_KIND, SNAPSHOT_VERSION)
    step = meta.get("step") if isinstance(meta, dict) else None
    return Snapshot(arrays, step, SNAPSHOT_VERSION, str(path))


# ----------------------------------------------------------------------------------------------- run identity
def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_info() -> dict[str, str]:
    """What produced a result: library versions, git revision, machine."""
    return {
        "jax": jax.__version__,
        "git": git_revision(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "backend": jax.default_backend(),
    }


def is_finished(folder: str | os.PathLike) -> bool:
    """A run folder counts as finished once its metrics file exists (it is written last, atomically)."""
    return (Path(folder) / METRICS_FILE).exists()
