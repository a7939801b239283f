"""The lane pool (imrl_jax.runtime.lane_pool): a lane's numbers do not depend on its batch's capacities, and a pool
of settings gives each setting what it gives alone, also after an interruption."""

import logging
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import flat_config, replace
from test_tasks import ADJACENT, SMALL, handmade_snapshot

from imrl_jax import files as R
from imrl_jax.agents import protocol as PR
from imrl_jax.agents import skill_agent as SA
from imrl_jax.agents import skills as S
from imrl_jax.envs.multivalley import EnvParams
from imrl_jax.learn import qlearning as ql
from imrl_jax.runtime import lane_pool as P
from imrl_jax.runtime import lanes as L
from imrl_jax.runtime import tasks as RT


def test_among_u_draws_the_kth_available_entry_whatever_follows_the_last():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 9))
        mask = rng.random(n) < 0.5
        u = float(rng.random())
        true = np.flatnonzero(mask)
        want = int(true[min(int(np.floor(u * len(true))), len(true) - 1)]) if len(true) else 0
        assert int(ql.among_u(jnp.float32(u), jnp.asarray(mask))) == want
        padded = np.concatenate([mask, np.zeros(int(rng.integers(1, 5)), bool)])  # slots never available
        assert int(ql.among_u(jnp.float32(u), jnp.asarray(padded))) == want
    # ε-greedy from two variates: greedy ties drawn among the best, exploration among all available
    q, mask = jnp.asarray([1.0, 3.0, 3.0, 0.0, 3.0]), jnp.asarray([True, True, False, True, True])
    assert [int(ql.epsilon_greedy_u2(jnp.asarray([0.5, u]), q, 0.1, mask)) for u in (0.1, 0.7)] == [1, 4]
    assert [int(ql.epsilon_greedy_u2(jnp.asarray([0.05, u]), q, 0.1, mask)) for u in (0.1, 0.4, 0.6, 0.9)] == [
        0, 1, 3, 4]


def test_a_lane_does_not_depend_on_the_capacities_of_its_batch():
    """The same lanes with more node, option and cluster slots and a larger search key: the same state after a
    chunk, bit for bit (the primitives' columns of the top level sit after the option slots)."""
    cfg = replace(SMALL, n_episodes=50, env=EnvParams(max_steps_in_episode=60), chunk_steps=400,
                              timeout_reset=True)
    parts = [S.skills_from_snapshot(handmade_snapshot(2, skills=ADJACENT[:5]), i, cfg) for i in range(2)]
    need = S.skills_capacity(parts)
    big = S.Capacity(need.nodes + 70, need.options + 5, need.clusters + 3, need.k * 4)
    out = {}
    for name, cap in (("own", need), ("big", big)):
        skills = S.stack_skills(parts, capacity=cap)
        agent = SA.SkillAgent(cfg, cap.options)
        st = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in (3, 4)]), skills)
        st = L.chunk_for(agent)(L.chunk_for(agent)(st, skills), skills)
        out[name] = (jax.device_get(st), cap.options)
    (a, oa), (b, ob) = out["own"], out["big"]
    assert int(a.record.count.min()) >= 3
    for f in ("s", "cluster", "need_choice", "s_start", "key"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for x, y in zip(jax.tree.leaves((a.env_state, a.record, a.smdp)), jax.tree.leaves((b.env_state, b.record, b.smdp)),
                    strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(np.where(a.choice < oa, a.choice, a.choice - oa + ob), b.choice)
    np.testing.assert_array_equal(a.option_w, b.option_w[:, :oa])
    np.testing.assert_array_equal(a.top_w[..., :oa], b.top_w[..., :oa])
    np.testing.assert_array_equal(a.top_w[..., oa:], b.top_w[..., ob:])
    assert (a.top_w != 0).any()
    with pytest.raises(ValueError, match="too small.*options"):
        S.stack_skills(parts, capacity=need._replace(options=need.options - 1))


def test_a_lane_without_skills_gives_the_same_numbers_with_one_option_slot():
    """One option slot (the exploration slot alone) makes the agent `skill_free`: it skips the skills' values and
    the nearest-node search. A lane without skills gives the same numbers as at a larger capacity, where the step
    does both: records, states, variates and the top level's primitive columns, bit for bit (its c(s) is not
    tracked without skills)."""
    cfg = replace(SMALL, n_episodes=50, env=EnvParams(max_steps_in_episode=60), chunk_steps=400,
                              timeout_reset=True)
    parts = [S.skills_from_snapshot(handmade_snapshot(2, n_options=6, skills=[]), i, cfg) for i in range(2)]
    need = S.skills_capacity(parts)
    assert need.options == 1 and P.lane_group(parts[0]) == P.NONE
    out = {}
    for name, cap in (("one", need), ("three", need._replace(options=3))):
        skills = S.stack_skills(parts, capacity=cap)
        agent = SA.SkillAgent(cfg, cap.options)
        assert agent.skill_free == (name == "one")
        st = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in (3, 4)]), skills)
        st = L.chunk_for(agent)(L.chunk_for(agent)(st, skills), skills)
        out[name] = (jax.device_get(st), cap.options)
    (a, oa), (b, ob) = out["one"], out["three"]
    assert int(a.record.count.min()) >= 3 and (a.top_w != 0).any()
    for f in ("s", "need_choice", "s_start", "key"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for x, y in zip(jax.tree.leaves((a.env_state, a.record, a.smdp)), jax.tree.leaves((b.env_state, b.record, b.smdp)),
                    strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.choice - oa + ob, b.choice)
    np.testing.assert_array_equal(a.top_w[..., oa:], b.top_w[..., ob:])


CFG = replace(SMALL, n_episodes=4, chunk_steps=300)


def _settings(tmp_path):
    """Two settings of other option capacities and lane counts, as snapshot files."""
    snaps = {"a": handmade_snapshot(3, n_options=12), "b": handmade_snapshot(2, n_options=6, skills=ADJACENT[:4])}
    seeds = {"a": [0, 1, 2], "b": [5, 6]}
    for k, v in snaps.items():
        R.write_npz(tmp_path / f"{k}.npz", v)
    items = [it for k in snaps for it in P.lane_items(k, tmp_path / f"{k}.npz", seeds[k], tmp_path / k)]
    parts = [S.skills_from_snapshot(snaps[k], i, CFG) for k in snaps for i in range(len(seeds[k]))]
    cap = S.skills_capacity(parts)
    alone = {}
    for k in snaps:  # each setting alone, at the pool's option capacity (its numbers do not depend on it)
        sk = S.stack_skills([S.skills_from_snapshot(snaps[k], i, CFG) for i in range(len(seeds[k]))],
                            capacity=cap)
        agent = SA.SkillAgent(CFG, cap.options)
        st = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds[k]]), sk)
        p = CFG.protocol
        st, _, _ = L.run_lanes(L.chunk_for(agent), st, sk, p.n_episodes, p.chunk_steps, p.step_cap, False, k)
        alone[k] = PR.records_to_arrays(st.record)
    return items, cap, alone, seeds


def _check(tmp_path, alone, seeds):
    for k, (lengths, tasks, solved) in alone.items():
        got = P.collect(CFG, k, seeds[k], tmp_path / k)
        assert PR.load_task_results(tmp_path / k).tasks.shape == tasks.shape and not list((tmp_path / k).glob("lane_*"))
        np.testing.assert_array_equal(got.steps_per_episode, lengths)
        np.testing.assert_array_equal(got.tasks, tasks)
        np.testing.assert_array_equal(got.solved, solved)
        assert got.timings["lane_steps"] >= CFG.protocol.n_episodes * len(got.seeds)


def test_the_pool_gives_each_setting_what_it_gives_alone(tmp_path):

    items, cap, alone, seeds = _settings(tmp_path)
    assert cap.options == 9  # the settings' own capacities differ (9 and 5): the pool holds both
    fcfg = flat_config(n_episodes=3, chunk_steps=300, env=CFG.protocol.env)
    flat = {"kind": "flat", "label": "flat", "seeds": [0, 1], "folder": str(tmp_path / "flat")}
    queue = P.WorkQueue.create(tmp_path, [*items[:2], flat, *items[2:]], cap)
    written = P.run_pool(CFG, queue, batch=2, progress=False, flat_config=fcfg)
    assert sorted(written) == sorted([str(tmp_path / "flat"), *(str(tmp_path / it["label"] / f"lane_{it['index']}.npz")
                                                                for it in items)])
    _check(tmp_path, alone, seeds)
    ref = RT.run_flat(fcfg, [0, 1], progress=False)
    np.testing.assert_array_equal(PR.load_task_results(tmp_path / "flat").steps_per_episode, ref.steps_per_episode)
    assert queue.claim() is None
    with pytest.raises(ValueError, match="batch"):
        P.run_pool(CFG, queue, batch=0)


def test_batch_rows_keeps_copies_where_they_cost_less_than_a_compile():
    # 4 of 10 rows left at 1 µs per row-step: 4 copies for 10⁶ steps cost 4 s, for 10⁷ steps 40 s (compile: 6 s)
    assert P.batch_rows(6, 10, 1e6, 1e-6, False, 6.0) == 10
    assert P.batch_rows(6, 10, 1e7, 1e-6, False, 6.0) == 6
    assert P.batch_rows(6, 10, 1e6, 1e-6, True, 6.0) == 6  # that size is compiled already
    assert P.batch_rows(12, 10, 1e6, 1e-6, False, 6.0) == 12  # the batch grows
    assert P.batch_rows(3, 0, 1e6, 1e-6, False, 6.0) == 3  # the first batch


def test_a_batch_that_keeps_copies_of_a_lane_gives_each_setting_what_it_gives_alone(tmp_path, monkeypatch, caplog):
    # A compile that costs more than any copy: every batch that loses a lane keeps its rows, with copies.
    monkeypatch.setattr(P, "COMPILE_S", 1e9)
    caplog.set_level(logging.INFO, logger="imrl_jax.runtime.lane_pool")
    items, cap, alone, seeds = _settings(tmp_path)
    queue = P.WorkQueue.create(tmp_path, items, cap)
    P.run_pool(CFG, queue, batch=3, progress=True)
    _check(tmp_path, alone, seeds)
    assert "(+1 copies)" in caplog.text


def test_an_interrupted_pool_goes_on_from_its_checkpoint(tmp_path, monkeypatch):
    items, cap, alone, seeds = _settings(tmp_path)
    real, calls = L.Chunk.__call__, []

    def dying(self, st, consts, **kw):  # the 6th chunk never returns, as if the process were killed
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", dying)
    ckpt = tmp_path / "pool_first.npz"
    with pytest.raises(KeyboardInterrupt):
        P.run_pool(CFG, P.WorkQueue.create(tmp_path, items, cap), batch=2, progress=False, checkpoint=ckpt,
                   checkpoint_every_s=0.0)
    monkeypatch.setattr(L.Chunk, "__call__", real)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "pool_copy.npz").write_bytes(ckpt.read_bytes())
    resume, held = P.resume_items(tmp_path)
    assert resume == [{"kind": "resume", "file": str(ckpt)}] and held
    assert list(tmp_path.glob("*/lane_*.npz"))  # lanes finished before the interruption are kept
    rest = [it for k in ("a", "b") for it in P.lane_items(k, tmp_path / f"{k}.npz", seeds[k], tmp_path / k)
            if (k, it["index"]) not in held]
    assert len(rest) + len(held) < len(items)
    with pytest.raises(FileNotFoundError, match="no results"):
        P.collect(CFG, "a", seeds["a"], tmp_path / "a")
    queue = P.WorkQueue.create(tmp_path, [*resume, *rest], cap)
    P.run_pool(CFG, queue, batch=2, progress=False, checkpoint=tmp_path / "pool_second.npz")
    _check(tmp_path, alone, seeds)
    assert not list(tmp_path.glob("pool_*.npz"))  # the checkpoints are gone once their settings are written
    # a pool of another config refuses the checkpoint
    other, _ = P.resume_items(tmp_path / "other")
    with pytest.raises(ValueError, match="another run"):
        P.run_pool(replace(CFG, n_episodes=5), P.WorkQueue.create(tmp_path / "other", other, cap),
                   progress=False)


def test_a_worker_left_without_lanes_takes_half_of_the_other_workers_batch(tmp_path, monkeypatch):
    """Two workers (threads of this process) on one queue: A claims every lane; B, finding the queue empty, waits
    until A hands half its batch over, runs those lanes, and each setting still gives what it gives alone."""
    import threading

    items, cap, alone, seeds = _settings(tmp_path)
    queue = P.WorkQueue.create(tmp_path, items, cap)
    real, chunks = L.Chunk.__call__, {"A": 0}

    def slow_a(self, st, consts, **kw):  # A's second chunk waits until B asks for lanes
        if threading.current_thread().name == "A":
            chunks["A"] += 1
            for _ in range(600):
                if chunks["A"] != 2 or queue.wanted():
                    break
                time.sleep(0.05)
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", slow_a)
    monkeypatch.setattr(P, "HAND_OVER_POLL_S", 0.0)
    written = {}
    a = threading.Thread(target=lambda: written.setdefault("A", P.run_pool(
        CFG, queue, batch=len(items), progress=False, checkpoint=tmp_path / "pool_A.npz", label="A")), name="A")
    a.start()
    for _ in range(600):  # until A holds every lane
        if not R.read_json(tmp_path / P.WorkQueue.FILE)["items"]:
            break
        time.sleep(0.05)
    written["B"] = P.run_pool(CFG, queue, batch=len(items), progress=False, checkpoint=tmp_path / "pool_B.npz",
                              label="B")
    a.join()
    n = len(items)
    # B ran the half A handed over (and perhaps, once done with it, a part of what A had left)
    assert len(written["B"]) >= n // 2 and len(written["A"]) >= 1 and len(written["A"]) + len(written["B"]) == n
    _check(tmp_path, alone, seeds)
    assert not list(tmp_path.glob("pool_*.npz"))  # hand-over file and checkpoints gone
    data = R.read_json(tmp_path / P.WorkQueue.FILE)
    assert data["workers"] == {} and data["wanted"] == [] and data["items"] == []
    # Alone, a worker with nothing to run does not wait.
    t = time.perf_counter()
    assert P.run_pool(CFG, queue, batch=2, progress=False) == [] and time.perf_counter() - t < 5


def test_the_queue_hands_out_each_item_once_and_resume_items_only_when_asked(tmp_path):
    cap = S.Capacity(64, 9, 4, 8)
    items = [{"kind": "resume", "file": "x.npz"}, {"kind": "setting", "label": "a"}, {"kind": "flat", "label": "f"}]
    one, two = P.WorkQueue.create(tmp_path, items, cap), P.WorkQueue(tmp_path)
    assert two.capacity == cap
    assert one.claim(resume_ok=False)["label"] == "a"
    assert two.claim()["kind"] == "resume"
    assert one.claim()["label"] == "f"
    assert one.claim() is None and two.claim() is None


def test_lanes_with_few_skills_batch_apart_with_their_own_capacity(tmp_path, monkeypatch):
    # Settings whose lanes have 8, 2 and 0 skills: the ones with 2 (fewer skills than the 4 valleys) form the FEW
    # group, the one with none the NONE group. A batch never mixes groups, each group's batches run with its own
    # (smaller) option capacity, and every setting still gives what it gives alone.
    snaps = {"many": handmade_snapshot(2, n_options=12), "two": handmade_snapshot(2, n_options=6, skills=ADJACENT[:2]),
             "none": handmade_snapshot(1, n_options=6, skills=[])}
    seeds = {"many": [0], "two": [2, 3], "none": [4]}
    parts, items, caps, alone = {}, [], {}, {}
    for k, snap in snaps.items():
        R.write_npz(tmp_path / f"{k}.npz", snap)
        parts[k] = [S.skills_from_snapshot(snap, i, CFG) for i in range(len(seeds[k]))]
        items += P.lane_items(k, tmp_path / f"{k}.npz", seeds[k], tmp_path / k, [P.lane_group(p) for p in parts[k]])
    assert [it["group"] for it in items] == [P.MANY] + [P.FEW] * 2 + [P.NONE]
    for g in (P.MANY, P.FEW, P.NONE):
        caps[g] = S.skills_capacity([p for k in snaps for p in parts[k] if P.lane_group(p) == g])
    assert caps[P.NONE].options == 1 < caps[P.FEW].options == 3 < caps[P.MANY].options  # exploration, two skills
    for k in snaps:  # each setting alone (at its group's capacity: the pool's shapes, so compiled once)
        cap = caps[P.lane_group(parts[k][0])]
        sk = S.stack_skills(parts[k], capacity=cap)
        agent = SA.SkillAgent(CFG, cap.options)
        st = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds[k]]), sk)
        p = CFG.protocol
        st, _, _ = L.run_lanes(L.chunk_for(agent), st, sk, p.n_episodes, p.chunk_steps, p.step_cap, False, k)
        alone[k] = PR.records_to_arrays(st.record)
    with pytest.raises(ValueError, match="no capacity for the lane groups"):
        P.WorkQueue.create(tmp_path / "bad", items, {P.MANY: caps[P.MANY]})

    real, calls = L.Chunk.__call__, []

    def spy(self, st, consts, **kw):
        n_skills = np.asarray(consts.table.option_valid)[:, 1:].sum(axis=1)
        groups = np.where(n_skills == 0, P.NONE, np.where(n_skills < 4, P.FEW, P.MANY))
        calls.append((self.agent.n_options, tuple(groups)))
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", spy)
    queue = P.WorkQueue.create(tmp_path, items, caps)
    assert queue.capacities == caps and queue.capacity.options == caps[P.MANY].options
    P.run_pool(CFG, queue, batch=2, progress=False)
    # Without groups the first batch would have taken a lane of "two" beside the one of "many".
    assert {(P.FEW, P.FEW), (P.MANY,), (P.NONE,)} <= {g for _, g in calls}
    for options, g in calls:
        assert len(set(g)) == 1  # one group per batch
        assert options == caps[g[0]].options
    for k, (lengths, tasks, solved) in alone.items():
        got = P.collect(CFG, k, seeds[k], tmp_path / k)
        np.testing.assert_array_equal(got.steps_per_episode, lengths)
        np.testing.assert_array_equal(got.tasks, tasks)
        np.testing.assert_array_equal(got.solved, solved)
