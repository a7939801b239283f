"""Everything the project writes: plain data only, written atomically, read back with checks.

* Results folders hold `run.json` (their identity: kind of run, config, seeds, skills digest; written first),
  `config.json` (what ran) and `metrics.npz` (arrays with a leading seed axis), written last. A writer refuses a
  folder of another run (`claim`), a reader files that disagree with the folder's identity (`verify_results`).
* Writes go through `.<name>.<pid>.<random>.tmp`, renamed into place, with the user's umask; `clean_stray_tmp`
  removes those a killed writer left. `check_writable` refuses an output path before any work.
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
import hashlib
import json
import logging
import os
import secrets
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from imrl_jax.config import from_dict, identity_dict
from imrl_jax.provenance import git_revision as git_revision  # re-exported
from imrl_jax.provenance import run_info as run_info  # re-exported

METRICS_FILE = "metrics.npz"
CONFIG_FILE = "config.json"
META_KEY = "__meta__"
FORMAT = "imrl-jax"

log = logging.getLogger(__name__)


class FileFormatError(ValueError):
    """A file that cannot be used: missing, unreadable, of another kind or format version, or not matching the run
    that reads it. The message names the file."""


# ----------------------------------------------------------------------------------------------- atomic writes
def _tmp_name(path: Path) -> Path:
    """The temporary name a write of `path` goes through: `.<name>.<pid>.<random>.tmp` in the same folder (the pid
    tells `clean_stray_tmp` whether its writer still runs)."""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def _atomic_write(path: Path, write) -> None:
    """Write through a temporary file in the same folder and rename it into place: a killed run never leaves a
    half-written file under the final name. The file gets the user's umask, as any file the user writes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the kernel applies the umask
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


def read_npz(path: str | os.PathLike, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays of an npz file (never unpickling): all of them, or those of `keys` that it holds (the others are
    not read). FileFormatError names the file when it cannot be read."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise FileFormatError(f"{path}: a single .npy array, not an npz archive")
            return {k: data[k] for k in data.files if keys is None or k in keys}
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
                 name: str = "snapshot", run: str | None = None):
        self._arrays = dict(arrays)
        self.step, self.version, self.name, self.run = step, version, name, run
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


def save_snapshot(path: str | os.PathLike, arrays: Mapping[str, Any], step: int | None = None,
                  run: str | None = None) -> None:
    """Write a development snapshot (entries as `Snapshot` documents them), checked before it is written. run: the
    key of the results folder's identity (`identity_key` of its run.json), kept in the snapshot's meta."""
    Snapshot({k: np.asarray(v) for k, v in arrays.items()}, step, name=str(path))
    meta = {"step": step} if run is None else {"step": step, "run": run}
    write_typed(path, SNAPSHOT_KIND, SNAPSHOT_VERSION, meta, arrays)


def load_snapshot(path: str | os.PathLike) -> Snapshot:
    """Read a development snapshot; a missing, corrupted or foreign file raises FileFormatError naming it. A file
    without `__meta__` but with every entry is read as format version 0 (snapshots written before versioning)."""
    path = Path(path)
    arrays = read_npz(path)
    if META_KEY not in arrays:
        return Snapshot(arrays, None, 0, str(path))
    meta, arrays = read_typed(path, SNAPSHOT_KIND, SNAPSHOT_VERSION)
    step = meta.get("step") if isinstance(meta, dict) else None
    run = meta.get("run") if isinstance(meta, dict) else None
    return Snapshot(arrays, step, SNAPSHOT_VERSION, str(path), run)


def check_snapshot_of(folder: str | os.PathLike, path: str | os.PathLike) -> None:
    """Refuse (FileFormatError naming it) a snapshot in a results folder that another run wrote: its run key (read
    from its meta entry alone) must be the folder's identity's. Snapshots and folders written before identity files
    carry none and pass."""
    folder, path = Path(folder), Path(path)
    doc = read_identity(folder)
    raw = read_npz(path, keys=(META_KEY,)).get(META_KEY)
    meta = _read_meta(path, raw).get("meta") if raw is not None else None
    run = meta.get("run") if isinstance(meta, dict) else None
    if doc is not None and run is not None and run != identity_key(doc):
        raise FileFormatError(f"{path} was written by another run than {folder / IDENTITY_FILE}; {FIX_FOLDER}")


# ----------------------------------------------------------------------------------------------- run identity
def is_finished(folder: str | os.PathLike) -> bool:
    """A run folder counts as finished once its metrics file exists (it is written last, atomically)."""
    return (Path(folder) / METRICS_FILE).exists()


# ----------------------------------------------------------------------------------------------- results folders
# A results folder carries its identity: `run.json`, written first, names the kind of run, its config, its seeds and
# whatever else its numbers depend on (a task-phase setting: the skills digest of the snapshot it starts from). A
# writer refuses a folder of another identity (`claim`), a reader a folder whose files disagree with it or with
# what the reader expects (`verify_results`); config.json and metrics.npz carry the identity's key.
IDENTITY_FILE = "run.json"
IDENTITY_VERSION = 1
RUN_KEY = "__run__"  # metrics.npz entry and config.json field: the key of the identity that wrote them
FIX = "delete it or choose another --out"
FIX_FOLDER = "delete that folder or choose another --out"


class RunIdentity:
    """Whose a results folder is: kind (e.g. "development", "tasks"), config (a config dataclass, or its dict as a
    results folder stores it), seeds, and extra entries (JSON data, e.g. skills=<digest>; None values are left out).
    `document()` is what run.json holds; `key()` a short hash of it; `differences(doc)` what a stored document has
    otherwise (config keys compared after reading the stored config into this config's class, so a field added
    later at its default changes nothing)."""

    def __init__(self, kind: str, config: Any, seeds: Sequence[int], **extra: Any):
        self.kind, self.config = str(kind), config
        self.seeds = [int(s) for s in seeds]
        self.extra = {k: _json(v) for k, v in sorted(extra.items()) if v is not None}
        self.typed = dataclasses.is_dataclass(config) and not isinstance(config, type)
        self.config_doc = _json(identity_dict(config) if self.typed else config)

    def document(self) -> dict[str, Any]:
        doc = {"format": FORMAT, "version": IDENTITY_VERSION, "kind": self.kind, "config": self.config_doc,
               "seeds": self.seeds, **self.extra}
        if self.typed:
            doc["config_type"] = type(self.config).__name__
        return doc

    def key(self) -> str:
        return identity_key(self.document())

    def differences(self, doc: Mapping[str, Any]) -> list[str]:
        """What the stored identity document `doc` has otherwise than this one ([] when it is this run's). Extra
        entries are compared where this identity has them."""
        out = []
        if doc.get("kind") != self.kind:
            out.append(f"kind {doc.get('kind')!r} there, {self.kind!r} here")
        if self.typed and doc.get("config_type", type(self.config).__name__) != type(self.config).__name__:
            out.append(f"config type {doc.get('config_type')!r} there, {type(self.config).__name__!r} here")
        else:
            out += self._config_differences(doc.get("config"))
        if [int(s) for s in doc.get("seeds", [])] != self.seeds:
            out.append(f"seeds {doc.get('seeds')} there, {self.seeds} here")
        for k, v in self.extra.items():
            if doc.get(k) != v:
                out.append(f"{k} {_short(doc.get(k))} there, {_short(v)} here")
        return out

    def _config_differences(self, stored: Any) -> list[str]:
        if self.typed:
            try:
                stored = _json(identity_dict(from_dict(type(self.config), stored)))
            except (TypeError, ValueError) as e:
                return [f"its config is no {type(self.config).__name__} ({e})"]
        a, b = _flat(stored if isinstance(stored, dict) else {"": stored}), _flat(self.config_doc)
        keys = set(a) | set(b) if self.typed else set(a)  # an untyped config (read from a file) may hold more
        diff = sorted(k for k in keys if a.get(k, "<missing>") != b.get(k, "<missing>"))
        if not diff:
            return []
        shown = ", ".join(f"{k} ({_short(a.get(k, '<missing>'))} there, {_short(b.get(k, '<missing>'))} here)"
                          for k in diff[:6])
        return [f"config differs in {shown}" + (f" and {len(diff) - 6} more" if len(diff) > 6 else "")]


def identity_key(doc: Mapping[str, Any]) -> str:
    """A short hash of an identity document (its format and version aside)."""
    blob = json.dumps({k: v for k, v in doc.items() if k not in ("format", "version")}, sort_keys=True,
                      default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:16]


def _json(x: Any) -> Any:
    return json.loads(json.dumps(x, sort_keys=True, default=str))


def _short(v: Any) -> str:
    s = json.dumps(v, default=str)
    return s if len(s) <= 40 else s[:18] + "…" + s[-18:]


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def read_identity(folder: str | os.PathLike) -> dict[str, Any] | None:
    """The identity document of a results folder (its run.json), or None where there is none."""
    path = Path(folder) / IDENTITY_FILE
    if not path.exists():
        return None
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or "kind" not in doc:
        raise FileFormatError(f"{path}: not an identity file of {FORMAT}; {FIX_FOLDER}")
    if not isinstance(doc.get("version"), int) or doc["version"] > IDENTITY_VERSION:
        raise FileFormatError(f"{path}: identity format version {doc.get('version')!r}; this code reads up to "
                              f"{IDENTITY_VERSION} (written by a newer imrl-jax?)")
    return doc


def write_identity(folder: str | os.PathLike, identity: RunIdentity) -> None:
    """Write `identity` as the folder's run.json (creating the folder)."""
    write_json(Path(folder) / IDENTITY_FILE, identity.document())


def _refuse(folder: Path, diffs: list[str]) -> FileFormatError:
    return FileFormatError(f"{folder} holds another run ({'; '.join(diffs)}); {FIX_FOLDER}")


def check_identity(folder: str | os.PathLike, identity: RunIdentity) -> bool:
    """True where `folder` holds this run (its run.json, or the config.json of a folder written before identity
    files, matches `identity`), False where it holds no run (missing, or without run.json, config.json and
    metrics.npz); another run's folder raises FileFormatError naming the folder, what differs and what to do."""
    folder = Path(folder)
    doc = read_identity(folder)
    if doc is None:
        if (folder / CONFIG_FILE).exists():
            meta = read_json(folder / CONFIG_FILE)
            if not isinstance(meta, dict) or "config" not in meta or "seeds" not in meta:
                raise FileFormatError(f"{folder / CONFIG_FILE}: no config and seeds; {FIX_FOLDER}")
            doc = {"kind": identity.kind, "config": meta["config"], "seeds": meta["seeds"], **identity.extra}
        elif (folder / METRICS_FILE).exists():
            raise FileFormatError(f"{folder} holds results without {IDENTITY_FILE} or {CONFIG_FILE}, of an unknown "
                                  f"run; {FIX_FOLDER}")
        else:
            return False
    diffs = identity.differences(doc)
    if diffs:
        raise _refuse(folder, diffs)
    return True


def check_writable(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Raise FileFormatError at once where `path` cannot become a folder that results are written to: a file is in
    its place or in place of one of its parents, or it (or, where it does not exist yet, its nearest existing
    parent) is not writable. Leaves nothing behind. Returns the path."""
    path = Path(path)
    probe = path
    while not probe.exists():
        if probe.is_symlink():
            raise FileFormatError(f"{what} {path}: {probe} is a broken link; {FIX}")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        where = "is a file" if probe == path else f"cannot be made: {probe} is a file"
        raise FileFormatError(f"{what} {path} {where}, not a folder; {FIX}")
    test = _tmp_name(probe / ".imrl-jax-write-test")
    try:
        os.close(os.open(test, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(test)
    except OSError as e:
        where = "" if probe == path else f" (its nearest existing parent {probe})"
        raise FileFormatError(f"{what} {path}{where} is not writable ({e.strerror}); {FIX}") from None
    return path


def clean_stray_tmp(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files (`.<name>.<pid>.<random>.tmp`) that writers killed mid-write left in `folder`;
    those of a process that still runs (other than this one) are kept. Returns the files removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for p in folder.glob(".*.tmp"):
        parts = p.name.split(".")
        pid = int(parts[-3]) if len(parts) >= 4 and parts[-3].isdigit() else None
        if pid is not None and pid != os.getpid() and _alive(pid):
            continue
        try:
            p.unlink()
            removed.append(p)
        except FileNotFoundError:
            pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child of this process (dead, not yet reaped) writes nothing more; looked at, not reaped
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None
    except (ChildProcessError, OSError, AttributeError):  # not a child: it runs, as far as this process can tell
        return True


def ensure_identity(folder: str | os.PathLike, identity: RunIdentity) -> str:
    """`check_identity`, then write the identity where the folder has none yet. Returns the key of the folder's
    identity (what its config.json and metrics.npz are to carry as `RUN_KEY`)."""
    check_identity(folder, identity)
    doc = read_identity(folder)
    if doc is None:
        write_identity(folder, identity)
        return identity.key()
    return identity_key(doc)


def claim(folder: str | os.PathLike, identity: RunIdentity) -> bool:
    """Make `folder` this run's before any work: `check_writable`, refuse it where it holds another run
    (`check_identity`), remove the temporary files a killed writer left (`clean_stray_tmp`) and write the identity
    first. Returns True where the folder holds this run finished already (its metrics file exists)."""
    folder = check_writable(folder)
    ensure_identity(folder, identity)
    clean_stray_tmp(folder)
    return is_finished(folder)


def verify_results(folder: str | os.PathLike, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray],
                   expected: RunIdentity | None, found: RunIdentity) -> None:
    """Refuse (FileFormatError naming the file and what to do) a results folder whose files disagree: `found` is
    the identity its config.json gives (meta: that file's contents, arrays: its metrics.npz); it must match the
    folder's run.json, which must match `expected` (None: any run); config.json's and metrics.npz's run keys must
    be run.json's. A folder written before identity files (no run.json) is checked by its config.json alone."""
    folder = Path(folder)
    doc = read_identity(folder)
    if doc is None:
        if expected is not None:
            plain = RunIdentity(expected.kind, expected.config, expected.seeds)  # the extras were not recorded then
            diffs = plain.differences({"kind": expected.kind, "config": found.config_doc, "seeds": found.seeds})
            if diffs:
                raise _refuse(folder, diffs)
            if expected.extra:
                log.warning("%s was written before identity files: its %s cannot be checked", folder,
                            ", ".join(expected.extra))
        return
    if expected is not None:
        diffs = expected.differences(doc)
        if diffs:
            raise _refuse(folder, diffs)
    own = found.differences(doc)
    if own:
        raise FileFormatError(f"{folder / CONFIG_FILE} does not belong to {folder / IDENTITY_FILE} ({'; '.join(own)}): "
                              f"replaced by another run's? {FIX_FOLDER}")
    key = identity_key(doc)
    if meta.get(RUN_KEY, key) != key:
        raise FileFormatError(f"{folder / CONFIG_FILE} was written by another run than {folder / IDENTITY_FILE}; "
                              f"{FIX_FOLDER}")
    have = arrays.get(RUN_KEY)
    if have is None and RUN_KEY not in meta:
        return  # both written before identity files, in a folder given its run.json later: checked by config.json
    if have is None or str(np.asarray(have)) != key:
        raise FileFormatError(f"{folder / METRICS_FILE} was written by another run than {folder / IDENTITY_FILE} "
                              f"(its run key {None if have is None else str(np.asarray(have))!r}, the folder's "
                              f"{key!r}); {FIX_FOLDER}")


def check_shape(path: str | os.PathLike, name: str, array: np.ndarray, shape: tuple) -> None:
    """Refuse an entry of a results file whose shape is not the one its run gives (None in `shape`: any size)."""
    got = np.shape(array)
    if len(got) < len(shape) or any(s is not None and g != s for g, s in zip(got, shape, strict=False)):
        raise FileFormatError(f"{path}: {name} has shape {got}, its run's config and seeds give {shape}; the file "
                              f"is another run's or damaged: {FIX_FOLDER}")
