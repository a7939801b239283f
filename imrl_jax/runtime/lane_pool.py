"""A pool of task-phase lanes: many settings' seeds through one batch of fixed size (Figure 7's speed).

`run_tasks_batch` runs one setting's lanes together until the slowest is done; as lanes finish the batch shrinks,
and a step of few lanes costs far more per lane (in a whole Figure 7, 7.4 µs per lane-step with
one lane left against 2.5 with ten). The pool keeps its batch full instead: every lane of every setting is an item
of a `WorkQueue` that the worker processes share, and when a lane has its episodes the next item takes its slot.
A lane's numbers do not depend on the batch it runs in nor on the batch's capacities (`skills.Capacity`; tested),
so each setting's results are those of `run_tasks_batch` on its own, bit for bit.

    queue = WorkQueue.create(folder, [*lane_items(label, snapshot, seeds, folder / label), ...], capacity)
    run_pool(config, queue, batch=20, checkpoint=...)      # each worker process (`pool_worker`)
    collect(config, label, seeds, folder / label)          # the parent, once the workers are done

A finished lane is written at once (`<setting folder>/lane_<k>.npz`). With `checkpoint`, the lanes a worker holds
are written there every `checkpoint_every_s`; the next run queues that file first (`resume_items`, a "resume" item)
and the worker that draws it takes its lanes over.

Lanes come in groups (`lane_group`): a lane with fewer skills than valleys chooses a primitive action on most steps,
so its top level works on every step, and a batch pays that for all its lanes; a lane without skills needs neither
skill values nor the nearest-node search, which the others' need. A batch therefore holds lanes of one group only
(it shrinks rather than take a lane of another), and each group has its own capacities (the queue's
`capacities`): lanes with few skills run with few option slots (docs/runtime.md), lanes without skills
with one, which leaves out the skills' part of the step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import logging
import os
import time
import uuid
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax import files
from imrl_jax.agents.protocol import TaskResults, records_to_arrays, task_identity
from imrl_jax.agents.skill_agent import SkillAgent, TaskConfig
from imrl_jax.agents.skills import Capacity, read_snapshot, skills_from_snapshot, stack_skills
from imrl_jax.runtime.lanes import Chunk, run_signature
from imrl_jax.runtime.tasks import check_checkpoint_path, run_flat
from imrl_jax.runtime.variates import variate_block

log = logging.getLogger(__name__)

NONE, FEW, MANY = "none", "few", "many"  # lane groups (`lane_group`)
# Lanes per batch. Since the top level and the full search work apart for the few lanes that need them
# (`tasks.FEW_LANES`), a lane-step costs less in a larger batch: 1.32 µs at 10 lanes, 1.17 at 15, 1.12 at 20
# (1.42, 1.44 and 1.38 before the few-lanes paths).
POOL_BATCH = 20
HAND_OVER_POLL_S = 1.0  # how often a worker with lanes looks whether another waits for some (`WorkQueue.wanted`)
# What compiling the chunk for a new batch size costs, s (4–8 s for the figure's lanes with skills): a
# batch that loses lanes keeps its size, with copies of a lane in their rows, where running those copies until its
# next lane ends would cost less (`batch_rows`).
COMPILE_S = 6.0


def batch_rows(live: int, rows: int, remaining_steps: float, lane_step_s: float, compiled: bool,
               compile_s: float = COMPILE_S) -> int:
    """Rows of a batch whose `live` lanes ran in `rows` rows: `rows` (padded with copies of a lane) where running
    the rows − live copies for `remaining_steps` more steps, at `lane_step_s` seconds per lane-step, costs less
    than compiling the chunk for `live` rows anew; else `live` (also where that size is compiled already, or the
    batch grows)."""
    if live >= rows or compiled:
        return live
    return rows if (rows - live) * lane_step_s * remaining_steps < compile_s else live


@dataclasses.dataclass(eq=False)  # compared by identity (`pending.remove`)
class _Lane:
    item: dict  # its queue item: label, snapshot, seed, index (its row in the setting's results), folder
    parts: tuple  # (table, offsets, values) of its development seed, host arrays
    state: Any = None  # the lane's TaskState as host arrays while it is out of the batch; None before it starts
    steps: int = 0
    core_s: float = 0.0  # its share of the chunks' wall time (a chunk's time over the lanes in it)
    count: int = 0  # episodes done, as of the last chunk


class WorkQueue:
    """Items shared by the worker processes through a JSON file in `folder`, claimed under an exclusive lock
    (`fcntl.flock`). An item is a dict with "kind": "lane" (`lane_items`), "flat" (label, seeds, folder,
    checkpoint) or "resume" (file: a pool checkpoint of an interrupted run). `capacity` is one `tasks.Capacity`
    for every lane or a dict of them per lane group ("" for lanes without one)."""

    FILE, LOCK = "pool_queue.json", "pool_queue.lock"

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    @classmethod
    def create(cls, folder: str | Path, items: Sequence[dict], capacity: Capacity | dict[str, Capacity]
               ) -> WorkQueue:
        caps = dict(capacity) if isinstance(capacity, dict) else {"": capacity}
        missing = sorted({it.get("group", "") for it in items if it["kind"] == "lane"} - set(caps))
        if missing:
            raise ValueError(f"no capacity for the lane groups {missing} (capacities given for {sorted(caps)})")
        q = cls(folder)
        files.check_writable(q.folder)
        q.folder.mkdir(parents=True, exist_ok=True)
        with q._locked():
            files.write_json(q.folder / cls.FILE, {"capacities": {g: list(c) for g, c in caps.items()},
                                                        "items": list(items)})
        return q

    @contextlib.contextmanager
    def _locked(self):
        with open(self.folder / self.LOCK, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    @property
    def capacities(self) -> dict[str, Capacity]:
        """The capacities of each lane group."""
        data = files.read_json(self.folder / self.FILE)
        return {g: Capacity(*c) for g, c in data["capacities"].items()}

    @property
    def capacity(self) -> Capacity:
        """One capacity for every lane: the only group's, or with several groups the largest of each field."""
        caps = list(self.capacities.values())
        return Capacity(*(max(c[i] for c in caps) for i in range(len(caps[0]))))

    # Hand-over at the end of a run: a worker whose queue and batch are empty while another still
    # runs lanes asks for some (`wait_for_item`); the other, at its next chunk, writes half its batch to a pool
    # checkpoint file and queues it as a "resume" item (`hand_over`). The queue's "workers" are the pids of the
    # workers running, its "wanted" those waiting for lanes.

    def register(self, name: str) -> None:
        """`name` (this process) runs lanes of this queue until `unregister`."""
        with self._locked():
            data = files.read_json(self.folder / self.FILE)
            data.setdefault("workers", {})[name] = os.getpid()
            files.write_json(self.folder / self.FILE, data)

    def unregister(self, name: str) -> None:
        with self._locked():
            data = files.read_json(self.folder / self.FILE)
            data.get("workers", {}).pop(name, None)
            data["wanted"] = [w for w in data.get("wanted", []) if w != name]
            files.write_json(self.folder / self.FILE, data)

    def wanted(self) -> bool:
        """Whether a live worker waits for lanes and the queue has no item (one could take instead, or one
        handed over to it already)."""
        data = files.read_json(self.folder / self.FILE)
        workers = data.get("workers", {})
        return not data["items"] and any(_alive(workers.get(w)) for w in data.get("wanted", []))

    def hand_over(self, item: dict) -> None:
        """Queue `item` (the lanes a worker gives up) for the first waiting worker (its "to": no other claims it)."""
        with self._locked():
            data = files.read_json(self.folder / self.FILE)
            workers = data.get("workers", {})
            to = next((w for w in data.get("wanted", []) if _alive(workers.get(w))), None)
            data["items"].append({**item, "to": to} if to is not None else item)
            files.write_json(self.folder / self.FILE, data)

    def wait_for_item(self, name: str, poll_s: float = 0.5) -> dict | None:
        """For a worker with nothing left to run: the next item, waiting (and saying so in "wanted") while another
        live worker of the queue still runs lanes it might hand over; None once no other worker runs any."""
        while True:
            with self._locked():
                data = files.read_json(self.folder / self.FILE)
                workers = data.get("workers", {})
                wanted = [w for w in data.get("wanted", []) if w != name]
                k = next((i for i, it in enumerate(data["items"]) if it.get("to", name) == name), None)
                item = data["items"].pop(k) if k is not None else None
                # Workers that wait themselves hand nothing over: with every other one waiting (or gone), stop.
                others = any(_alive(pid) for w, pid in workers.items() if w != name and w not in wanted)
                if item is None and others:
                    wanted.append(name)
                data["wanted"] = wanted
                files.write_json(self.folder / self.FILE, data)
            if item is not None or not others:
                return item
            time.sleep(poll_s)

    def claim(self, resume_ok: bool = True, group: str | None = None, name: str | None = None) -> dict | None:
        """The first item left (skipping "resume" items unless `resume_ok`, lanes of another group than `group`
        when it is given, and items handed over to another worker than `name`), removed from the queue; None if
        none."""
        with self._locked():
            data = files.read_json(self.folder / self.FILE)
            for i, item in enumerate(data["items"]):
                other = group is not None and item["kind"] == "lane" and item.get("group", "") != group
                other = other or item.get("to", name) != name
                if (resume_ok or item["kind"] != "resume") and not other:
                    del data["items"][i]
                    files.write_json(self.folder / self.FILE, data)
                    return item
        return None


def _alive(pid) -> bool:
    """Whether process `pid` runs (a zombie, dead but not yet reaped by its parent, does not)."""
    if pid is None:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{int(pid)}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _host(tree):
    return jax.tree.map(lambda x: np.array(x), tree)  # a copy: the device buffers are donated to the next chunk


def _row(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _signature(config, caps: dict[str, Capacity]) -> dict:
    return run_signature(config, layout="action_last", variates=variate_block(config.protocol.chunk_steps),
                         choice_draw="u2", capacities={g: list(c) for g, c in sorted(caps.items())}, pool=True,
                         lane_state="node")  # the lane state carries its nearest node


def lane_group(parts: tuple, n_valleys: int = 2) -> str:
    """NONE for a lane without skills (its capacity, one option slot, makes its agent `skill_free`: no skill
    values, no nearest-node search), FEW for one with fewer skills than the domain has valleys (some valley has
    none: there the top level chooses a primitive action on every step), else MANY. parts:
    `skills.skills_from_snapshot` of the lane."""
    table = parts[0]
    n_skills = int(np.count_nonzero(np.asarray(table["option_valid"])[1:]))  # slot 0 is exploration
    return NONE if n_skills == 0 else FEW if n_skills < n_valleys**2 else MANY


def lane_items(label: str, snapshot: str | Path, seeds: Sequence[int], folder: str | Path,
               groups: Sequence[str] | None = None) -> list[dict]:
    """Queue items for the lanes of one setting (lane k: development seed k, RNG seed seeds[k]) whose results are
    not in `folder` yet; groups[k]: lane k's group (`lane_group`; default "")."""
    groups = list(groups) if groups is not None else [""] * len(seeds)
    if len(groups) != len(seeds):
        raise ValueError(f"{label}: {len(groups)} groups for {len(seeds)} seeds")
    doc = files.read_identity(folder) if Path(folder).is_dir() else None
    run = {} if doc is None else {"run": files.identity_key(doc)}  # the setting folder's run, kept in its lane files
    return [{"kind": "lane", "label": label, "snapshot": str(snapshot), "seed": int(s), "index": k,
             "folder": str(folder), "group": str(g), **run}
            for k, (s, g) in enumerate(zip(seeds, groups, strict=True)) if not _lane_file(folder, k).exists()]


def _lane_file(folder: str | Path, index: int) -> Path:
    return Path(folder) / f"lane_{index}.npz"


def claim_setting(config: TaskConfig, seeds: Sequence[int], folder: str | Path, skills: str | None = None) -> bool:
    """Make `folder` the results folder of a setting before its lanes are queued (`files.claim`, the identity of
    `protocol.task_identity` with the skills digest of its snapshot): refused where it holds another run. Returns
    True where the setting is finished there."""
    return files.claim(folder, task_identity(config, seeds, skills))


def collect(config: TaskConfig, label: str, seeds: Sequence[int], folder: str | Path,
            skills: str | None = None) -> TaskResults:
    """A setting's results from the lane files the pool wrote into `folder`, saved there as `TaskResults` (with
    the skills digest `skills` in its identity). The folder must be this setting's (`files.check_identity`) and
    every lane file this run's, of one lane's shape; else FileFormatError names the file."""
    folder = Path(folder)
    ident = task_identity(config, seeds, skills)
    files.check_identity(folder, ident)
    doc = files.read_identity(folder)
    missing = [k for k in range(len(seeds)) if not _lane_file(folder, k).exists()]
    if missing:
        raise FileNotFoundError(f"{label}: lanes {missing} have no results in {folder} yet (run the pool again)")
    rows = [files.read_npz(_lane_file(folder, k)) for k in range(len(seeds))]
    n_ep = config.protocol.n_episodes
    for k, r in enumerate(rows):
        path = _lane_file(folder, k)
        for name in ("steps_per_episode", "tasks", "solved"):
            if name not in r:
                raise files.FileFormatError(f"{path}: no {name!r} entry; {files.FIX}")
            files.check_shape(path, name, r[name], (n_ep,))
        if doc is not None and files.RUN_KEY in r and str(r[files.RUN_KEY]) != files.identity_key(doc):
            raise files.FileFormatError(f"{path} is a lane of another run than {folder / files.IDENTITY_FILE}; "
                                        f"{files.FIX}")
    lane_steps, core_s = int(sum(int(r["steps"]) for r in rows)), float(sum(float(r["core_s"]) for r in rows))
    res = TaskResults(config=config, seeds=[int(s) for s in seeds], label=label,
                        steps_per_episode=np.stack([r["steps_per_episode"] for r in rows]),
                        tasks=np.stack([r["tasks"] for r in rows]), solved=np.stack([r["solved"] for r in rows]),
                        total_steps=int(max(int(r["steps"]) for r in rows)),
                        timings={"lane_steps": lane_steps, "core_s": core_s,
                                 "lane_steps_per_core_s": lane_steps / max(core_s, 1e-9), "pool": True})
    res.save(folder, skills=skills)
    for k in range(len(seeds)):
        _lane_file(folder, k).unlink()
    return res


def run_pool(config: TaskConfig, queue: WorkQueue, batch: int = POOL_BATCH, progress: bool = True,
             checkpoint: str | Path | None = None, checkpoint_every_s: float = 300.0, flat_config=None,
             label: str = "pool") -> list[str]:
    """Claim items from `queue` and run them until it is empty: lanes through a batch of `batch` (a finished lane
    is written to its setting's folder as lane_<index>.npz; `collect` makes the setting's results of them), the
    flat agent (with `flat_config`) on its own when claimed. A batch holds lanes of one group, with that group's
    capacities; when the queue has no more lanes of its group it shrinks, and once empty it takes the next lane
    of any group. Returns the files and folders written."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    check_checkpoint_path(checkpoint)  # before any compile: its folder must be writable
    caps = queue.capacities
    agents: dict[int, tuple] = {}  # option capacity -> (agent, jitted init, chunk)

    def agent_for(cap: Capacity) -> tuple:
        if cap.options not in agents:
            agent = SkillAgent(config, cap.options)
            agents[cap.options] = (agent, jax.jit(jax.vmap(agent.init)), functools.partial(Chunk(agent), donate=True))
        return agents[cap.options]

    def group_of(ln_or_item) -> str:
        item = ln_or_item.item if isinstance(ln_or_item, _Lane) else ln_or_item
        return item.get("group", "")

    n_ep, cap_steps = config.protocol.n_episodes, config.protocol.step_cap
    signature = _signature(config, caps)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    pending: deque[_Lane] = deque()  # lanes of a resumed pool that wait for a slot
    slots: list[_Lane] = []
    written: list[str] = []
    t0 = saved = time.perf_counter()
    shapes_seen: set = set()
    snapshots: dict[str, dict] = {}

    def parts_of(item: dict) -> tuple:
        if item["snapshot"] not in snapshots:  # lanes come a setting at a time: keep only the last snapshot read
            snapshots.clear()
            snapshots[item["snapshot"]] = read_snapshot(item["snapshot"])
        return skills_from_snapshot(snapshots[item["snapshot"]], int(item["index"]), config, item["snapshot"])

    def start(item: dict) -> _Lane:
        ln = _Lane(item, parts_of(item))
        cap = caps[group_of(item)]
        sk = stack_skills([ln.parts], config.protocol.n_valleys, cap)
        ln.state = _row(_host(agent_for(cap)[1](jax.random.PRNGKey(int(item["seed"]))[None], sk)), 0)
        return ln

    def resume(path: Path) -> None:
        # Each lane's state is read onto a fresh lane of its group (the same pytree and shapes).
        ck, states = files.read_checkpoint(path, signature,
                                           template=lambda ck: [start(e["item"]).state for e in ck["lanes"]])
        for e, state in zip(ck["lanes"], states, strict=True):
            pending.append(_Lane(e["item"], parts_of(e["item"]), state=state, steps=e["steps"], core_s=e["core_s"]))
        if progress:
            log.info("[%s] resumed %d lanes from %s", label, len(ck["lanes"]), path)

    def write_lanes(path: Path, lanes: list[_Lane]) -> None:
        files.write_checkpoint(path, signature, {"lanes": [
            {"item": ln.item, "steps": ln.steps, "core_s": ln.core_s} for ln in lanes]},
            tree=[ln.state for ln in lanes])

    def write_ckpt() -> None:
        write_lanes(ckpt, [*slots, *pending])

    def finish(ln: _Lane) -> None:
        lengths, tasks_, solved = records_to_arrays(ln.state.record)
        path = _lane_file(ln.item["folder"], ln.item["index"])
        path.parent.mkdir(parents=True, exist_ok=True)
        run = {files.RUN_KEY: np.asarray(ln.item["run"])} if "run" in ln.item else {}
        files.write_npz(path, {"steps_per_episode": lengths, "tasks": tasks_, "solved": solved,
                               "steps": np.int64(ln.steps), "core_s": np.float64(ln.core_s), **run})
        written.append(str(path))
        if progress:
            log.info("[%s] %s lane %s done: %.1f M steps, %.0f core-s", label, ln.item["label"], ln.item["index"],
                     ln.steps / 1e6, ln.core_s)

    def to_host(carry) -> None:
        host = _host(carry)
        for k, ln in enumerate(slots):
            ln.state = _row(host, k)

    def detach() -> None:
        """The batch is about to change (or wait): its lanes' states to the host, to be stacked anew."""
        nonlocal carry
        if carry is not None:
            to_host(carry)
            carry = None

    carry = consts = None
    rows, lane_step_s = 0, 0.0  # the last batch's rows (lanes and copies) and its cost per row-step, s
    last_group = None
    total_steps = 0
    asked = -HAND_OVER_POLL_S  # when this worker last looked whether another waits for lanes
    queue.register(label)
    try:
        while True:
            # Fill the free slots: waiting lanes first, then the next item of the queue, of the batch's group.
            while len(slots) < batch:
                group = group_of(slots[0]) if slots else None
                waiting = next((ln for ln in pending if group is None or group_of(ln) == group), None)
                if waiting is not None:
                    detach()
                    pending.remove(waiting)
                    slots.append(waiting)
                    continue
                item = queue.claim(resume_ok=True, group=group, name=label)
                if item is None:
                    if slots:
                        break
                    if ckpt is not None:  # it holds nothing now
                        ckpt.unlink(missing_ok=True)
                    item = queue.wait_for_item(label)  # lanes another worker hands over, or None once it is done
                    if item is None:
                        break
                if item["kind"] == "flat":
                    detach()  # the batch waits on the host meanwhile
                    r = run_flat(flat_config, item["seeds"], progress=progress, checkpoint=item.get("checkpoint"))
                    r.save(item["folder"])
                    written.append(str(item["folder"]))
                elif item["kind"] == "resume":
                    resume(Path(item["file"]))
                    if ckpt is not None:  # its lanes are in this pool's checkpoint before the file goes
                        detach()
                        write_ckpt()
                    Path(item["file"]).unlink(missing_ok=True)
                else:
                    detach()
                    slots.append(start(item))
            if not slots:
                break
            cap = caps[group_of(slots[0])]
            _, _, chunk = agent_for(cap)
            if carry is None:
                # Lanes that left without a successor: their rows run on as copies of the first lane (whose numbers
                # they do not change) until the next lane ends, where that costs less than a compile, and the batch
                # decides again then. A lane's steps left: its episodes left at its mean episode length so far (an
                # overestimate, as episodes get shorter).
                left = [min((n_ep - ln.count) * ln.steps / max(ln.count, 1), cap_steps - ln.steps) for ln in slots]
                if group_of(slots[0]) != last_group:  # another group's chunk compiles anyway
                    rows, last_group = 0, group_of(slots[0])
                rows = batch_rows(len(slots), rows, min(left), lane_step_s,
                                  (len(slots), cap.nodes, cap.options) in shapes_seen, COMPILE_S)
                copies = rows - len(slots)
                parts = [ln.parts for ln in slots] + [slots[0].parts] * copies
                # Every batch of a group has the group's node slots, whichever lanes it holds: one shape per batch
                # size, compiled once for both workers (trimmed to the batch's lanes, the slots changed with them and
                # each change compiled anew; the search looks at every node on ~1 step in 10 only).
                consts = stack_skills(parts, config.protocol.n_valleys, cap)
                carry = jax.tree.map(lambda *x: jnp.stack(x), *[ln.state for ln in slots + [slots[0]] * copies])
            shape = (rows, int(consts.nodes.valid.shape[1]), cap.options)
            tc = time.perf_counter()
            carry = chunk(carry, consts)
            counts = np.asarray(jax.device_get(carry.record.count))[: len(slots)]  # the copies' rows aside
            dt = time.perf_counter() - tc
            total_steps += config.protocol.chunk_steps
            new = shape not in shapes_seen
            shapes_seen.add(shape)
            if not new:
                lane_step_s = dt / (rows * config.protocol.chunk_steps)
            for ln, c in zip(slots, counts, strict=True):
                ln.steps += config.protocol.chunk_steps
                ln.core_s += dt / len(slots)
                ln.count = int(c)
            done = (counts >= n_ep) | (np.array([ln.steps for ln in slots]) >= cap_steps)
            if progress and (done.any() or new or total_steps % (50 * config.protocol.chunk_steps) == 0):
                log.info(f"[{label}] {time.perf_counter() - t0:7.1f} s  lanes {len(slots):2d}"
                         + (f" (+{rows - len(slots)} copies)" if rows > len(slots) else "")
                         + f"  node slots {shape[1]}  option slots {shape[2]}  "
                         f"episodes {counts.min()}..{counts.max()} of {n_ep}"
                         + (f"  (compiled, {dt:.1f} s)" if new else ""))
            if done.any():
                detach()
                for ln, d in zip(slots, done, strict=True):
                    if d:
                        finish(ln)
                slots = [ln for ln, d in zip(slots, done, strict=True) if not d]
            if len(slots) >= 2 and time.perf_counter() - asked >= HAND_OVER_POLL_S:
                asked = time.perf_counter()
                hand = queue.wanted()
            else:
                hand = False
            if hand:
                # Another worker has nothing left to run: it takes half of this batch, and the two cores share the
                # end of the run. The lanes are in the hand-over file before they leave this worker's checkpoint,
                # so an interruption in between runs them twice (the same numbers) rather than loses them.
                detach()
                give, slots = slots[1::2], slots[0::2]
                path = queue.folder / f"pool_handoff_{uuid.uuid4().hex[:8]}.npz"
                write_lanes(path, give)
                queue.hand_over({"kind": "resume", "file": str(path)})
                if ckpt is not None:
                    write_ckpt()
                if progress:
                    log.info("[%s] handed %d lanes over to a waiting worker (%s)", label, len(give), path.name)
            if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s and slots:
                if carry is not None:
                    to_host(carry)
                write_ckpt()
                saved = time.perf_counter()
    finally:
        queue.unregister(label)
    if ckpt is not None:
        ckpt.unlink(missing_ok=True)
    return written


def pool_worker(queue_folder: str, config: TaskConfig, flat_config=None, batch: int = POOL_BATCH,
                progress: bool = True,
                checkpoint_every_s: float = 300.0, cache_dir: str | None = None) -> list[str]:
    """A worker process of `imrl_jax.runtime.cores.map_on_cores`: `run_pool` on the shared queue, with a checkpoint file
    of its own in the queue's folder. `cache_dir`: a JAX compilation cache the workers share (same shapes, one
    compile)."""
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    name = f"pool_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    return run_pool(config, WorkQueue(queue_folder), batch, progress, Path(queue_folder) / f"{name}.npz",
                    checkpoint_every_s, flat_config, label=name)


def resume_items(folder: str | Path) -> tuple[list[dict], set[tuple[str, int]]]:
    """The pool checkpoints an interrupted run left in `folder`, as queue items, and the lanes (label, index) they
    hold (read from the checkpoints themselves: written atomically, they are what a worker will resume)."""
    items, held = [], set()
    for path in sorted(Path(folder).glob("pool_*.npz")):
        ck, _ = files.read_checkpoint(path, None)
        items.append({"kind": "resume", "file": str(path)})
        held |= {(e["item"]["label"], int(e["item"]["index"])) for e in ck["lanes"]}
    return items, held
