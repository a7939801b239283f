"""The lane pool (imrl_jax.runtime.lane_pool): a lane's numbers do not depend on its batch's capacities, and a pool
of settings gives each setting what it gives alone, with copies in its rows, after an interruption, and with the
end of a run shared over the workers (through an in-process executor; tests/test_executor.py runs it on local
processes and on Ray)."""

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
from imrl_jax.runtime import executor as EX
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


def pool_settings(tmp_path):
    """Two settings of other option capacities and lane counts, as snapshot files: (snapshots, seeds, lane items,
    one capacity for both)."""
    snaps = {"a": handmade_snapshot(3, n_options=12), "b": handmade_snapshot(2, n_options=6, skills=ADJACENT[:4])}
    seeds = {"a": [0, 1, 2], "b": [5, 6]}
    tmp_path.mkdir(parents=True, exist_ok=True)
    for k, v in snaps.items():
        R.write_npz(tmp_path / f"{k}.npz", v)
    items = [it for k in snaps for it in P.lane_items(k, tmp_path / f"{k}.npz", seeds[k], tmp_path / k)]
    parts = [S.skills_from_snapshot(snaps[k], i, CFG) for k in snaps for i in range(len(seeds[k]))]
    return snaps, seeds, items, S.skills_capacity(parts)


def _settings(tmp_path):
    """`pool_settings` and each setting's records run alone."""
    snaps, seeds, items, cap = pool_settings(tmp_path)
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
    written = P.run_pool(CFG, items, cap, EX.InlineExecutor(), batch=2, progress=False,
                         flat=(fcfg, [0, 1], tmp_path / "flat"))
    assert sorted(written) == sorted([str(tmp_path / "flat"), *(str(tmp_path / it["label"] / f"lane_{it['index']}.npz")
                                                                for it in items)])
    _check(tmp_path, alone, seeds)
    ref = RT.run_flat(fcfg, [0, 1], progress=False)
    np.testing.assert_array_equal(PR.load_task_results(tmp_path / "flat").steps_per_episode, ref.steps_per_episode)
    with pytest.raises(ValueError, match="batch"):
        P.run_pool(CFG, items, cap, EX.InlineExecutor(), batch=0)
    with pytest.raises(ValueError, match="no capacity for the lane groups"):
        P.run_pool(CFG, [{**items[0], "group": P.FEW}], cap, EX.InlineExecutor())


def test_batch_rows_keeps_copies_where_they_cost_less_than_a_compile():
    # 4 of 10 rows left at 1 µs per row-step: 4 copies for 10⁶ steps cost 4 s, for 10⁷ steps 40 s (compile: 6 s)
    assert P.batch_rows(6, 10, 1e6, 1e-6, False, 6.0) == 10
    assert P.batch_rows(6, 10, 1e7, 1e-6, False, 6.0) == 6
    assert P.batch_rows(6, 10, 1e6, 1e-6, True, 6.0) == 6  # that size is compiled already
    assert P.batch_rows(12, 10, 1e6, 1e-6, False, 6.0) == 12  # the batch grows
    assert P.batch_rows(3, 0, 1e6, 1e-6, False, 6.0) == 3  # the first batch


def _spy_rows(monkeypatch) -> list[int]:
    real, rows = L.Chunk.__call__, []

    def spy(self, st, consts, **kw):
        rows.append(int(st.record.count.shape[0]))
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", spy)
    return rows


def test_a_batch_that_keeps_copies_of_a_lane_gives_each_setting_what_it_gives_alone(tmp_path, monkeypatch):
    # A compile that costs more than any copy: every batch that loses a lane keeps its rows, with copies.
    monkeypatch.setattr(P, "COMPILE_S", 1e9)
    items, cap, alone, seeds = _settings(tmp_path)
    rows = _spy_rows(monkeypatch)
    P.run_pool(CFG, items, cap, EX.InlineExecutor(), batch=3, progress=False)
    _check(tmp_path, alone, seeds)
    # 3 lanes, then the 2 left in a segment of their own, padded to the size compiled: every batch has 3 rows
    assert set(rows) == {3}


def test_an_interrupted_pool_goes_on_from_its_checkpoint(tmp_path, monkeypatch):
    """Interrupted in its 6th chunk (one chunk per segment, a checkpoint after each): the same call goes on with
    the lanes started before, reruns no finished lane, and gives each setting what it gives alone."""
    items, cap, alone, seeds = _settings(tmp_path)
    real, calls = L.Chunk.__call__, []

    def dying(self, st, consts, **kw):  # the 6th chunk never returns, as if the process were killed
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", dying)
    ckpt = tmp_path / "pool_checkpoint.npz"
    kw = {"batch": 2, "progress": False, "checkpoint": ckpt, "checkpoint_every_s": 0.0, "segment_s": 0.0,
          "end_segment_s": 0.0}
    with pytest.raises(EX.ExecutorError, match="lane segment.*KeyboardInterrupt"):
        P.run_pool(CFG, items, cap, EX.InlineExecutor(), **kw)
    monkeypatch.setattr(L.Chunk, "__call__", real)
    done_before = sorted(str(p) for p in tmp_path.glob("*/lane_*.npz"))
    assert ckpt.exists() and done_before  # lanes finished before the interruption are kept
    with pytest.raises(FileNotFoundError, match="no results"):
        P.collect(CFG, "a", seeds["a"], tmp_path / "a")
    rest = [it for k in ("a", "b") for it in P.lane_items(k, tmp_path / f"{k}.npz", seeds[k], tmp_path / k)]
    assert len(rest) + len(done_before) == len(items)
    written = P.run_pool(CFG, rest, cap, EX.InlineExecutor(), **kw)
    assert not set(written) & set(done_before)  # no finished lane ran again
    _check(tmp_path, alone, seeds)
    assert not ckpt.exists()  # the checkpoint is gone once its lanes are written
    # a pool of another config refuses the checkpoint
    ckpt.write_bytes(b"")
    R.write_checkpoint(ckpt, P._signature(CFG, {"": cap}), {"lanes": []}, tree=[])
    with pytest.raises(ValueError, match="another run"):
        P.run_pool(replace(CFG, n_episodes=5), rest, cap, EX.InlineExecutor(), checkpoint=ckpt, progress=False)


def test_the_end_of_a_run_is_shared_over_the_workers(tmp_path):
    """Two workers: each call takes the unfinished lanes' even share (not a full batch for the first worker and
    nothing for the second), and once no lane waits the segments are short, so the last lanes are shared out
    again; every setting still gives what it gives alone."""
    items, cap, alone, seeds = _settings(tmp_path)
    ex = EX.InlineExecutor(workers=2)
    P.run_pool(CFG, items, cap, ex, batch=len(items), progress=False, segment_s=30.0, end_segment_s=0.0)
    # every worker's share fits one batch: the end of the run from the start
    segments = [(len(args[2]), len(args[3]), args[4]) for fn, args, _ in ex.calls if fn is P.run_segment]
    assert segments[:2] == [(3, 0, 0.0), (2, 0, 0.0)]  # 5 lanes: 3 and 2 (an even share), no spares, short
    # after each short segment the lanes are shared out again: never more than half (rounded up) in one call
    assert len(segments) > 2 and all(n <= 3 for n, _, _ in segments)
    _check(tmp_path, alone, seeds)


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
        P.run_pool(CFG, items, {P.MANY: caps[P.MANY]}, EX.InlineExecutor())

    real, calls = L.Chunk.__call__, []

    def spy(self, st, consts, **kw):
        n_skills = np.asarray(consts.table.option_valid)[:, 1:].sum(axis=1)
        groups = np.where(n_skills == 0, P.NONE, np.where(n_skills < 4, P.FEW, P.MANY))
        calls.append((self.agent.n_options, tuple(groups)))
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", spy)
    P.run_pool(CFG, items, caps, EX.InlineExecutor(), batch=2, progress=False)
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
