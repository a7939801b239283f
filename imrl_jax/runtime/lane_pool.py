"""The Figure 7 lane pool: many settings' lanes through full batches, balanced over an executor's workers.

A setting's lanes differ a lot in length (5–50 M steps), and a batch that shrinks as its lanes finish costs far more
per lane-step (in a whole Figure 7, 7.4 µs with one lane left against 2.5 with ten). The pool keeps its batches full:
every lane of every setting waits in one queue on the driver, longest settings first, and the workers run segments:

    written = run_pool(config, items, capacities, executor, batch=20, checkpoint=out / "pool_checkpoint.npz")
    collect(config, label, seeds, folder)          # a setting's results from its lane files

- **A segment** (`run_segment`, one executor call) runs one batch of lanes of one group for about `segment_s`
  seconds: the lanes' states and skills go to the worker as arrays, the chunk runs, a finished lane's slot is taken
  by one of the segment's spare lanes, and the lanes come back as arrays: finished ones with their records,
  the others with their state. A lane's numbers depend neither on its batch nor on its batch's capacities (tested),
  so a setting's results are those of `tasks.run_tasks_batch` on its own, bit for bit, on any executor.
- **Balancing [D]**: the driver keeps one call in flight per worker, each with up to `batch` lanes of the first
  waiting lane's group (longest settings first), and spare lanes while plenty wait. Once no lane waits, a call takes
  the unfinished lanes' even share and runs `end_segment_s`, so the last long lanes spread over the workers rather
  than one worker running them while the others idle.
- **Groups [D]** (`lane_group`): MANY (at least one skill per valley), FEW (fewer skills than valleys: the top
  level chooses a primitive on most steps and would make its whole batch pay for that) and NONE (no skills: one
  option slot, the `skill_free` step); a batch holds one group with the group's capacities (`skills.Capacity`), so a
  batch size compiles once per worker process (a JAX compilation cache shared by the workers of one machine).
- **Files**: only the driver writes. A finished lane is written at once to `<setting folder>/lane_<k>.npz`; every
  `checkpoint_every_s` the started lanes' latest states (those in flight as they were sent) go to `checkpoint`.
  The same call started again after an interruption (SIGKILL of the driver included: the workers die with it)
  skips the finished lanes and continues the others from the checkpoint.
- **A dead worker**: the executor runs its segment again (its inputs are the lanes' states, so the numbers are the
  same), else the run stops with an error naming the segment's lanes; the checkpoint keeps what was done.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import logging
import os
import time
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
from imrl_jax.runtime.executor import Executor
from imrl_jax.runtime.lanes import Chunk, lane_sharding, run_signature
from imrl_jax.runtime.tasks import check_checkpoint_path, run_flat
from imrl_jax.runtime.variates import variate_block

log = logging.getLogger(__name__)

NONE, FEW, MANY = "none", "few", "many"  # lane groups (`lane_group`)
# Lanes per batch. Since the top level and the full search work apart for the few lanes that need them
# (`tasks.FEW_LANES`), a lane-step costs less in a larger batch: 1.32 µs at 10 lanes, 1.17 at 15, 1.12 at 20
# (1.42, 1.44 and 1.38 before the few-lanes paths).
POOL_BATCH = 20
# What compiling the chunk for a new batch size costs, s (4–8 s for the figure's lanes with skills): a
# batch that loses lanes keeps its size, with copies of a lane in their rows, where running those copies until its
# next lane ends would cost less (`batch_rows`).
COMPILE_S = 6.0
# A segment's length, s: long enough that sending a batch's states (~5 MB a lane) both ways costs < 1 % of it;
# at the end of a run, short enough that the last lanes are shared out again soon.
SEGMENT_S = 60.0
END_SEGMENT_S = 15.0


def batch_rows(live: int, rows: int, remaining_steps: float, lane_step_s: float, compiled: bool,
               compile_s: float = COMPILE_S) -> int:
    """Rows of a batch whose `live` lanes ran in `rows` rows: `rows` (padded with copies of a lane) where running
    the rows − live copies for `remaining_steps` more steps, at `lane_step_s` seconds per lane-step, costs less
    than compiling the chunk for `live` rows anew; else `live` (also where that size is compiled already, or the
    batch grows)."""
    if live >= rows or compiled:
        return live
    return rows if (rows - live) * lane_step_s * remaining_steps < compile_s else live



@functools.lru_cache(maxsize=8)
def _agent(config: TaskConfig, options: int) -> tuple:
    """The agent of `options` option slots, its jitted init and chunk: made once per worker process (a memo, like
    jit's cache), so the segments of one run compile each batch shape once."""
    agent = SkillAgent(config, options)
    return agent, jax.jit(jax.vmap(agent.init)), functools.partial(Chunk(agent), donate=True)


def _host(tree):
    return jax.tree.map(lambda x: np.array(x), tree)  # a copy: the device buffers are donated to the next chunk


def _row(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def fresh_state(config: TaskConfig, cap: Capacity, parts: tuple, seed: int, n_valleys: int | None = None):
    """A lane's initial state (host arrays) at capacity `cap`."""
    _, init, _ = _agent(config, cap.options)
    sk = stack_skills([parts], n_valleys or config.protocol.n_valleys, cap)
    return _row(_host(init(jax.random.PRNGKey(int(seed))[None], sk)), 0)


def state_template(config: TaskConfig, cap: Capacity, parts: tuple):
    """Zeros of a lane's state shapes at capacity `cap` (no compile): what a checkpoint's states are read onto."""
    agent, _, _ = _agent(config, cap.options)
    sk = stack_skills([parts], config.protocol.n_valleys, cap)
    shapes = jax.eval_shape(lambda k, s: _row(jax.vmap(agent.init)(k, s), 0), jax.random.PRNGKey(0)[None], sk)
    return jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes)


def pad_rows(live: int, compiled: set, cap: Capacity, remaining_steps: float, budget_s: float,
             lane_step_s: float, compile_s: float = COMPILE_S) -> int:
    """Rows of a segment's first batch of `live` lanes: the smallest batch size compiled already (`compiled`:
    (rows, nodes, options) shapes) that is larger, where running its copies for the segment (or until a lane ends)
    costs less than compiling the chunk for `live` rows; else `live`. At the end of a run the workers' shares of
    the last lanes change size at every segment: each size would compile anew."""
    if (live, cap.nodes, cap.options) in compiled or lane_step_s <= 0:
        return live
    larger = sorted(r for r, n, o in compiled if n == cap.nodes and o == cap.options and r > live)
    if not larger:
        return live
    rows = larger[0]
    steps = min(remaining_steps, budget_s / (lane_step_s * rows))
    return rows if (rows - live) * lane_step_s * steps < compile_s else live


def run_segment(config: TaskConfig, cap: Sequence[int], lanes: list[dict], spares: list[dict], budget_s: float,
                compiled: Sequence[Sequence[int]] = (), cache_dir: str | None = None, label: str = "pool",
                progress: bool = False, lane_step_s: float = 0.0) -> dict:
    """One executor call of the pool: `lanes` (dicts with "id", "seed", "parts" (the lane's skills as host arrays),
    "state" (None: not started), "steps", "core_s", "count") through one batch at capacity `cap` for about
    `budget_s` seconds (compiles not counted); a finished lane's slot goes to the next of `spares`. Returns
    {"lanes": every lane that started, with "done" and, where done, "record" (lengths, tasks, solved); "compiled":
    the batch shapes compiled; "lane_step_s": the last cost per row-step}. Spares that did not start are not
    returned. compiled, lane_step_s: the shapes compiled before in this run and the cost per row-step seen
    (`pad_rows`, `batch_rows`)."""
    if cache_dir:  # the workers of one machine compile each batch shape once between them
        os.makedirs(cache_dir, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    cap = Capacity(*cap)
    _, _, chunk = _agent(config, cap.options)
    p = config.protocol
    n_ep, cap_steps = p.n_episodes, p.step_cap
    shapes_seen = {tuple(s) for s in compiled}
    queue = deque(spares)
    out: list[dict] = []

    def start(ln: dict) -> dict:
        ln = dict(ln)
        if ln["state"] is None:
            ln["state"] = fresh_state(config, cap, ln["parts"], ln["seed"])
        return ln

    slots = [start(ln) for ln in lanes]
    t0 = time.perf_counter()
    carry = consts = None
    rows = 0
    while slots:
        if carry is None:
            # Lanes that left without a successor: their rows run on as copies of the first lane (whose numbers
            # they do not change) where that costs less than compiling a smaller batch. A lane's steps left: its
            # episodes left at its mean episode length so far (an overestimate, as episodes get shorter).
            left = [min((n_ep - ln["count"]) * ln["steps"] / max(ln["count"], 1), cap_steps - ln["steps"])
                    for ln in slots]
            if rows == 0:  # the segment's first batch: a larger size compiled already, padded with copies
                rows = pad_rows(len(slots), shapes_seen, cap, min(left), budget_s, lane_step_s)
            else:
                rows = batch_rows(len(slots), rows, min(left), lane_step_s,
                                  (len(slots), cap.nodes, cap.options) in shapes_seen, COMPILE_S)
            copies = rows - len(slots)
            consts = stack_skills([ln["parts"] for ln in slots] + [slots[0]["parts"]] * copies, p.n_valleys, cap)
            carry = jax.tree.map(lambda *x: jnp.stack(x), *[ln["state"] for ln in slots + [slots[0]] * copies])
            shard = lane_sharding(rows)  # over the devices of an accelerator worker (identity on one device)
            consts, carry = shard(consts), shard(carry)
        shape = (rows, cap.nodes, cap.options)
        tc = time.perf_counter()
        carry = chunk(carry, consts)
        counts = np.asarray(jax.device_get(carry.record.count))[: len(slots)]  # the copies' rows aside
        dt = time.perf_counter() - tc
        new = shape not in shapes_seen
        shapes_seen.add(shape)
        if new:  # the budget is for running lanes: a compile (seconds, on a fresh worker) does not count
            t0 += dt
        else:
            lane_step_s = dt / (rows * p.chunk_steps)
        for ln, c in zip(slots, counts, strict=True):
            ln["steps"] += p.chunk_steps
            ln["core_s"] += dt / len(slots)
            ln["count"] = int(c)
        done = (counts >= n_ep) | (np.array([ln["steps"] for ln in slots]) >= cap_steps)
        over = time.perf_counter() - t0 >= budget_s
        if done.any() or over:
            host = _host(carry)
            carry = None
            for k, ln in enumerate(slots):
                ln["state"] = _row(host, k)
        if done.any():
            keep = []
            for ln, d in zip(slots, done, strict=True):
                if d:
                    ln["done"], ln["record"] = True, records_to_arrays(ln["state"].record)
                    ln["state"] = None
                    out.append(ln)
                    if progress:
                        log.info("[%s] lane %s done: %.1f M steps, %.0f core-s", label, ln["id"], ln["steps"] / 1e6,
                                 ln["core_s"])
                else:
                    keep.append(ln)
            slots = keep
            while queue and len(slots) < len(lanes) and not over:
                slots.append(start(queue.popleft()))
        if over:
            break
    for ln in slots:
        ln["done"] = False
        out.append(ln)
    for ln in out:
        ln.pop("parts", None)  # the driver has them
    return {"lanes": out, "compiled": sorted(shapes_seen), "lane_step_s": lane_step_s}


@dataclasses.dataclass(eq=False)
class _Lane:
    item: dict  # label, snapshot, seed, index (its row in the setting's results), folder, group, run
    state: Any = None  # host arrays of its latest state back on the driver; None before it starts
    steps: int = 0
    core_s: float = 0.0
    count: int = 0  # episodes done, as of its latest state

    @property
    def id(self) -> str:
        return f"{self.item['label']}/{self.item['index']}"


def _signature(config, caps: dict[str, Capacity]) -> dict:
    return run_signature(config, layout="action_last", variates=variate_block(config.protocol.chunk_steps),
                         choice_draw="u2", capacities={g: list(c) for g, c in sorted(caps.items())}, pool=True,
                         lane_state="node", driver=True)  # the lane state carries its nearest node


def run_pool(config: TaskConfig, items: Sequence[dict], capacity: Capacity | dict[str, Capacity],
             executor: Executor, batch: int = POOL_BATCH, progress: bool = True,
             checkpoint: str | Path | None = None, checkpoint_every_s: float = 300.0, flat: tuple | None = None,
             segment_s: float = SEGMENT_S, end_segment_s: float = END_SEGMENT_S, cache_dir: str | None = None,
             label: str = "pool") -> list[str]:
    """Run the lanes `items` (`lane_items`, in the order they should start: longest first) through segments on
    `executor`'s workers (module docstring) and write each finished lane to its setting's folder. flat:
    (FlatConfig, seeds, folder) for the flat agent, one call of its own submitted first and saved to its folder.
    capacity: one `skills.Capacity` for every lane, or one per lane group. checkpoint: the driver's file of the
    started lanes' states; a call that finds it continues from it. Returns the files and folders written."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    check_checkpoint_path(checkpoint)  # before any work: its folder must be writable
    caps = dict(capacity) if isinstance(capacity, dict) else {"": capacity}
    missing = sorted({it.get("group", "") for it in items} - set(caps))
    if missing:
        raise ValueError(f"no capacity for the lane groups {missing} (capacities given for {sorted(caps)})")
    signature = _signature(config, caps)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    snapshots: dict[str, Any] = {}
    parts: dict[str, tuple] = {}

    def parts_of(ln: _Lane) -> tuple:
        if ln.id not in parts:
            snap = ln.item["snapshot"]
            if snap not in snapshots:  # lanes come a setting at a time: keep only the last snapshot read
                snapshots.clear()
                snapshots[snap] = read_snapshot(snap)
            parts[ln.id] = skills_from_snapshot(snapshots[snap], int(ln.item["index"]), config, snap)
        return parts[ln.id]

    pending: deque[_Lane] = deque()
    if ckpt is not None and ckpt.exists():
        def template(ck):
            return [state_template(config, caps[e["item"].get("group", "")], parts_of(_Lane(e["item"])))
                    for e in ck["lanes"]]

        ck, states = files.read_checkpoint(ckpt, signature, template=template)
        held = set()
        for e, st in zip(ck["lanes"], states, strict=True):
            if _lane_file(e["item"]["folder"], e["item"]["index"]).exists():
                continue  # finished after that checkpoint was written
            pending.append(_Lane(e["item"], st, e["steps"], e["core_s"], e["count"]))
            held.add(pending[-1].id)
        if progress:
            log.info("[%s] resumed %d started lanes from %s", label, len(pending), ckpt)
        pending.extend(_Lane(it) for it in items if _Lane(it).id not in held)
    else:
        pending.extend(_Lane(it) for it in items)
    n_lanes = len(pending)
    written: list[str] = []
    flying: dict[cf.Future, list[_Lane]] = {}
    compiled: set = set()
    step_cost = {"s": 0.0}  # the latest cost per row-step a segment measured
    t0 = saved = time.perf_counter()
    n_done = 0

    def write_ckpt() -> None:
        lanes = [ln for ln in [*pending, *(x for v in flying.values() for x in v)] if ln.state is not None]
        files.write_checkpoint(ckpt, signature, {"lanes": [
            {"item": ln.item, "steps": ln.steps, "core_s": ln.core_s, "count": ln.count} for ln in lanes]},
            tree=[ln.state for ln in lanes])

    def finish(ln: _Lane, rec: dict) -> None:
        lengths, tasks_, solved = rec["record"]
        path = _lane_file(ln.item["folder"], ln.item["index"])
        path.parent.mkdir(parents=True, exist_ok=True)
        run = {files.RUN_KEY: np.asarray(ln.item["run"])} if "run" in ln.item else {}
        files.write_npz(path, {"steps_per_episode": lengths, "tasks": tasks_, "solved": solved,
                               "steps": np.int64(rec["steps"]), "core_s": np.float64(rec["core_s"]), **run})
        written.append(str(path))

    def send(ln: _Lane) -> dict:
        return {"id": ln.id, "seed": int(ln.item["seed"]), "parts": parts_of(ln), "state": ln.state,
                "steps": ln.steps, "core_s": ln.core_s, "count": ln.count}

    def submit() -> None:
        group = pending[0].item.get("group", "")
        same = [ln for ln in pending if ln.item.get("group", "") == group]
        unfinished = len(pending) + sum(len(v) for v in flying.values())
        lane_workers = max(1, executor.workers - (flat_future is not None))  # the flat agent holds one meanwhile
        share = -(-unfinished // lane_workers)
        take = same[: max(1, min(batch, share))]
        rest = len(same) - len(take)
        plenty = rest >= executor.workers * batch
        spares = same[len(take): len(take) + batch // 2] if plenty else []
        lanes = take + spares
        for ln in lanes:
            pending.remove(ln)
        # The end of a run: every worker's share fits one batch; short segments share the last lanes out again.
        budget = segment_s if unfinished > executor.workers * batch else end_segment_s
        ids = ", ".join(ln.id for ln in lanes[:6]) + (" …" if len(lanes) > 6 else "")
        f = executor.submit(run_segment, config, tuple(caps[group]), [send(ln) for ln in take],
                            [send(ln) for ln in spares], budget, sorted(compiled), cache_dir, label, False,
                            step_cost["s"], label=f"lane segment ({len(lanes)} lanes: {ids})")
        flying[f] = lanes

    flat_future = None
    if flat is not None:
        fcfg, fseeds, ffolder = flat
        flat_future = executor.submit(run_flat, fcfg, list(fseeds), False, label="flat agent")
    try:
        while pending or flying or flat_future is not None:
            busy = len(flying) + (flat_future is not None)
            while pending and busy < executor.workers:
                submit()
                busy += 1
            wait = [*flying] + ([flat_future] if flat_future is not None else [])
            done, _ = cf.wait(wait, return_when=cf.FIRST_COMPLETED)
            for f in done:
                if f is flat_future:
                    res = f.result()
                    res.save(ffolder)
                    written.append(str(ffolder))
                    flat_future = None
                    if progress:
                        log.info("[%s] flat agent done (%.0f s)", label, time.perf_counter() - t0)
                    continue
                lanes = flying.pop(f)
                back = f.result()  # ExecutorError names the segment's lanes
                compiled.update(tuple(s) for s in back["compiled"])
                step_cost["s"] = back["lane_step_s"] or step_cost["s"]
                by_id = {ln.id: ln for ln in lanes}
                returned = set()
                for rec in back["lanes"]:
                    ln = by_id[rec["id"]]
                    returned.add(ln.id)
                    ln.steps, ln.core_s, ln.count = rec["steps"], rec["core_s"], rec["count"]
                    if rec["done"]:
                        finish(ln, rec)
                        ln.state = None
                        n_done += 1
                    else:
                        ln.state = rec["state"]
                # Back to the front of the queue: the started lanes, then the spares that did not start.
                finished = {r["id"] for r in back["lanes"] if r["done"]}
                again = [ln for ln in lanes if ln.id in returned and ln.id not in finished]
                again += [ln for ln in lanes if ln.id not in returned]
                pending.extendleft(reversed(again))
                if progress:
                    log.info("[%s] %7.1f s  lanes done %d of %d, waiting %d, in flight %d", label,
                             time.perf_counter() - t0, n_done, n_lanes, len(pending),
                             sum(len(v) for v in flying.values()))
            if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s and (pending or flying):
                write_ckpt()
                saved = time.perf_counter()
    finally:
        for f in flying:
            f.cancel()
    if ckpt is not None:
        ckpt.unlink(missing_ok=True)
    return written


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


