"""Checks robofft's Robomimic simulator (robomimic_sim.py) and demonstrators (robomimic_demos.py) on real robosuite,
and prints what it measures.

    .venv-robomimic/bin/python libero_bridge/python/robomimic_selftest.py [--n N] [--quick]

Checks: every task's observation and action width against DPPO's table and the object vector against robosuite
1.4.1's definitions; the API's errors; DPPO's success criterion on a scripted success and a scripted failure
(Lift, Can), replayed through reset/step in chunks, and the episode cap's truncation; that the same (seed,
episode) gives bit-identical observations in another slot, after other episodes, and in another process; the
round trip of demonstrations through both dataset layouts. Measures: step time per low-level step and per chunk,
reset and build time, memory per process with k envs, the demonstrators' success at several dial settings
(N episodes each, default 10; --quick: 4). Exits non-zero if any check failed.
"""

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import robomimic_demos as rd  # noqa: E402
import robomimic_sim as rs  # noqa: E402

EXPECTED = {"lift": (19, 7), "can": (23, 7), "square": (23, 7), "transport": (59, 14)}
failures = []


def check(cond, what):
    print(f"  {'ok  ' if cond else 'FAIL'} {what}", flush=True)
    if not cond:
        failures.append(what)


def fact(what):
    print(f"  --   {what}", flush=True)


def section(title):
    print(f"\n== {title}", flush=True)


def raises(fn, needle):
    """Whether fn() raises ValueError whose message holds `needle` (the bad value)."""
    try:
        fn()
    except ValueError as e:
        return needle in str(e)
    return False


# ---- widths, object layout, errors ------------------------------------------------------------------------------

def widths():
    section("observation and action widths (DPPO: 19/23/23/59, 7/7/7/14)")
    for k, (task, (obs_dim, act_dim)) in enumerate(EXPECTED.items()):
        t0 = time.perf_counter()
        r = rs.reset(100 + k, task, 0)
        built = time.perf_counter() - t0
        env = rs._slots[100 + k].env
        d = rs.describe(task)
        check(r["obs"].shape == (obs_dim,) and d["obs_dim"] == obs_dim and sum(d["key_dims"]) == obs_dim,
              f"{task}: observation width {r['obs'].shape[0]} (expected {obs_dim}; keys {d['key_dims']})")
        check(env.action_dim == act_dim == d["action_dim"], f"{task}: action width {env.action_dim} (expected {act_dim})")
        fact(f"{task}: build + first reset {built:.2f} s; act_steps {d['act_steps']}, cap {d['max_episode_steps']}")


def object_layout():
    section("the object vector is robosuite 1.4.1's (checked by independent formulas, after 3 random steps)")
    rng = np.random.default_rng(5)
    for k, task in enumerate(EXPECTED):
        slot = 100 + k
        rs.reset(slot, task, 1)
        out = rs.step(slot, rng.uniform(-0.5, 0.5, (3, EXPECTED[task][1])).tolist())
        raw = rs._slots[slot].raw
        n_robot = 9 * len(rs.TASKS[task]["robots"])
        obj = out["obs"][n_robot:]
        if task == "lift":
            want = np.concatenate([raw["cube_pos"], raw["cube_quat"], raw["robot0_eef_pos"] - raw["cube_pos"]])
            ok = np.array_equal(obj, want)
        elif task in ("can", "square"):
            from scipy.spatial.transform import Rotation

            name = {"can": "Can", "square": "SquareNut"}[task]
            hand = Rotation.from_quat(raw["robot0_eef_quat"])
            rel_pos = hand.inv().apply(raw[f"{name}_pos"] - raw["robot0_eef_pos"])
            rel_rot = hand.inv() * Rotation.from_quat(raw[f"{name}_quat"])
            # robosuite's mat2quat works in float32 (in 1.4.1 as here), hence the 1e-6.
            ok = (np.array_equal(obj[:7], np.concatenate([raw[f"{name}_pos"], raw[f"{name}_quat"]]))
                  and np.allclose(obj[7:10], rel_pos, atol=1e-6)
                  and abs(abs(np.dot(obj[10:14], rel_rot.as_quat())) - 1) < 1e-6)
        else:
            os15 = raw["object-state"]
            # 1.5 keeps the same 41 numbers, with the two contact flags (its 27, 28) moved to the end in 1.4.1.
            ok = np.array_equal(obj, np.concatenate([os15[:27], os15[29:], os15[27:29]]))
        check(ok, f"{task}: object = {', '.join(rs.OBJECT_LAYOUT[task])}")


def errors():
    section("errors name the bad value")
    check(raises(lambda: rs.reset(0, "stack", 0), "'stack'"), "unknown task")
    check(raises(lambda: rs.step(987, [[0.0] * 7]), "987"), "a slot never reset")
    rs.reset(0, "lift", 0)
    check(raises(lambda: rs.step(0, [[0.0] * 6]), "6 numbers"), "wrong action width (6 for lift)")
    check(raises(lambda: rs.step(0, [[0.0] * 7, [0.0] * 8]), "action 1 has 8"), "wrong width in a chunk's 2nd action")
    check(raises(lambda: rs.step(0, [[float("nan")] + [0.0] * 6]), "non-finite"), "a non-finite action")
    check(raises(lambda: rs.reset(0, "lift", -1), "-1"), "a negative seed")


# ---- determinism ------------------------------------------------------------------------------------------------

def episode_trace(slot, task, seed, episode, n_chunks=10):
    """Observations of (seed, episode) under fixed pseudo-random chunks, as one byte string."""
    H, A = rs.TASKS[task]["act_steps"], rs.TASKS[task]["action_dim"]
    rng = np.random.default_rng(123)
    parts = [rs.reset(slot, task, seed, episode)["obs"]]
    for _ in range(n_chunks):
        parts.append(rs.step(slot, rng.uniform(-1, 1, (H, A)).tolist())["obs"])
    return np.stack(parts).tobytes()


CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import robomimic_selftest as st, robomimic_sim as rs, hashlib
mode = sys.argv[2]
if mode == "trace":
    print(json.dumps(hashlib.sha256(st.episode_trace(0, "lift", 7, 3)).hexdigest()))
else:
    out = {"import": rs.process_info()["rss_bytes"]}
    task, ks = mode.split(":")
    for k in range(int(ks)):
        rs.reset(k, task, 0)
        rs.step(k, [[0.0] * rs.TASKS[task]["action_dim"]] * 4)
        out[str(k + 1)] = rs.process_info()["rss_bytes"]
    print(json.dumps(out))
"""


def child(mode):
    p = subprocess.run([sys.executable, "-c", CHILD, HERE, mode], stdin=subprocess.DEVNULL, capture_output=True,
                       text=True, timeout=300)
    if p.returncode != 0:
        raise RuntimeError(f"child {mode} failed: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def determinism():
    section("the same (seed, episode) gives the same episode")
    a = episode_trace(1, "lift", 7, 3)
    episode_trace(2, "lift", 7, 4)  # slot 2 runs another episode first
    b = episode_trace(2, "lift", 7, 3)
    c = episode_trace(1, "lift", 7, 4)
    check(a == b, "lift: bit-identical observations in another slot after another episode (10 chunks)")
    check(a != c, "lift: another episode differs")
    check(child("trace") == hashlib.sha256(a).hexdigest(), "lift: bit-identical in another process")
    for k, task in enumerate(("can", "square", "transport")):
        x = episode_trace(100 + k + 1, task, 11, 2, n_chunks=4)
        y = episode_trace(3, task, 11, 2, n_chunks=4)
        check(x == y, f"{task}: bit-identical in another slot (4 chunks)")


# ---- success criterion and cap ----------------------------------------------------------------------------------

def replay(slot, task, demo, H):
    """Replays a demonstration's actions through reset/step in chunks of H, then holds still (gripper as it
    was) to the cap. Returns (step replies, observations after each chunk)."""
    rs.reset(slot, task, demo["seed"], demo["episode"])
    actions = list(demo["actions"])
    hold = np.zeros(rs.TASKS[task]["action_dim"])
    hold[-1] = actions[-1][-1]
    outs = []
    while True:
        chunk = actions[:H] or [hold] * H
        actions = actions[H:]
        chunk = chunk + [hold] * (H - len(chunk))
        outs.append(rs.step(slot, np.asarray(chunk).tolist()))
        if outs[-1]["truncated"]:
            return outs


def criterion():
    section("DPPO's success criterion (a chunk whose every step is rewarded) and the episode cap")
    for task, seed in (("lift", 3), ("can", 3)):
        H, cap = rs.TASKS[task]["act_steps"], rs.TASKS[task]["max_episode_steps"]
        good = rd.record_demo(task, seed, 0)
        bad = next(d for d in (rd.record_demo(task, seed, e, p_bad=1.0) for e in range(1, 20)) if d["bad"] == "offset")
        for demo, want in ((good, True), (bad, False)):
            outs = replay(0, task, demo, H)
            rewards = np.concatenate([o["rewards"] for o in outs])
            n_chunks = sum(o["success"] for o in outs)
            first = next((i for i, o in enumerate(outs) if o["success"]), None)
            label = "scripted success" if want else "scripted failure (grasp 4-6 cm off)"
            check(outs[-1]["episode_success"] == want and demo["success"] == want,
                  f"{task}: {label} -> episode_success {outs[-1]['episode_success']}")
            check(len(rewards) == cap and outs[-1]["steps"] == cap, f"{task}: the episode stops at {cap} low-level steps")
            consistent = all(o["success"] == (len(o["rewards"]) == H and bool(np.all(o["rewards"] >= 1))) for o in outs)
            check(consistent, f"{task}: success == all H rewards are 1, chunk by chunk")
            fact(f"{task} {label}: demo {len(demo['actions'])} steps; rewarded steps {int(rewards.sum())}; "
                 f"successful chunks {n_chunks}; first at chunk {first}")
    # A chunk length that does not divide the cap: the last chunk is cut short, truncated, and cannot succeed.
    rs.reset(0, "lift", 0)
    outs = []
    while not (outs and outs[-1]["truncated"]):
        outs.append(rs.step(0, [[0.0] * 6 + [-1.0]] * 7))
    check(outs[-1]["executed"] == 300 % 7 and outs[-1]["steps"] == 300 and not outs[-1]["success"],
          f"lift, chunks of 7: last chunk runs {outs[-1]['executed']} of 7 steps, truncated at {outs[-1]['steps']}")
    check(raises(lambda: rs.step(0, [[0.0] * 7]), "cap of 300"), "a step after truncation is refused")


# ---- timing and memory ------------------------------------------------------------------------------------------

def timing(n_chunks):
    section(f"time (random actions in [-1, 1], {n_chunks} chunks after 5 warm-up; machine load "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    for k, task in enumerate(EXPECTED):
        slot = 100 + k
        H, A = rs.TASKS[task]["act_steps"], rs.TASKS[task]["action_dim"]
        rng = np.random.default_rng(0)
        resets = []
        for e in range(5):
            resets.append(rs.reset(slot, task, 0, e)["python_seconds"])
        for _ in range(5):
            rs.step(slot, rng.uniform(-1, 1, (H, A)).tolist())
        times = []
        cpu0 = time.process_time()
        for _ in range(n_chunks):
            out = rs.step(slot, rng.uniform(-1, 1, (H, A)).tolist())
            times.append(out["python_seconds"])
        cpu = (time.process_time() - cpu0) / n_chunks  # CPU time: what the machine's load does not inflate
        chunk = float(np.mean(times))
        fact(f"{task}: {chunk / H * 1e3:.1f} ms per low-level step ({cpu / H * 1e3:.1f} ms CPU), "
             f"{chunk * 1e3:.1f} ms per chunk of {H}; reset {np.mean(resets) * 1e3:.1f} ms (hard_reset False)")


def memory():
    section("memory per process (RSS, a fresh process per line)")
    for mode in ("lift:4", "transport:2"):
        m = child(mode)
        task = mode.split(":")[0]
        mb = {k: v / 2**20 for k, v in m.items()}
        per = [mb[str(k + 1)] - mb[str(k)] for k in range(1, len(m) - 1)]
        fact(f"{task}: after import {mb['import']:.0f} MB; with k envs: "
             + ", ".join(f"k={k} {mb[k]:.0f} MB" for k in sorted(m) if k != "import")
             + (f"; each further env +{np.mean(per):.0f} MB" if per else ""))


# ---- demonstrators and datasets ---------------------------------------------------------------------------------

DIALS = [
    ("lift", 0.0, 0.0), ("lift", 0.5, 0.0), ("lift", 0.0, 0.5),
    ("can", 0.0, 0.0), ("can", 0.5, 0.0), ("can", 0.0, 0.3),
    ("square", 0.0, 0.0), ("square", 0.5, 0.0),
    ("transport", 0.0, 0.0),  # no p_bad row: an "offset" along the hammer's handle can still grip it
]


def dials(n):
    section(f"scripted demonstrators: success by DPPO's criterion, {n} episodes per dial (seed 0)")
    kept = {}
    for task, p, sigma in DIALS:
        t0 = time.perf_counter()
        demos = rd.record_demos(task, 0, n, p_bad=p, sigma=sigma)
        s = rd.summary(demos)
        secs = time.perf_counter() - t0
        fact(f"{task:6s} p_bad {p:.1f} sigma {sigma:.1f}: success {s['success_rate']:.0%} "
             f"({s['bad']} bad), mean length {s['mean_length']:.0f} steps, {secs / n:.1f} s per episode")
        if p == 0 and sigma == 0:
            check(s["success_rate"] >= 0.9, f"{task}: the clean demonstrator succeeds >= 90 %")
        if p > 0 and sigma == 0:
            check(all(d["success"] == (d["bad"] is None) for d in demos), f"{task}: exactly the bad episodes fail")
        kept[(task, p, sigma)] = demos
    return kept


def roundtrip(demos):
    section("dataset round trip: DPPO npz and robomimic HDF5")
    import h5py

    task = "lift"
    arrays = rd.demo_arrays(task, demos)
    with tempfile.TemporaryDirectory() as tmp:
        h5 = os.path.join(tmp, "low_dim.hdf5")
        rd.write_robomimic_hdf5(h5, task, demos)
        rd.write_dppo(os.path.join(tmp, "direct"), arrays)
        rd.write_dppo(os.path.join(tmp, "raw"), arrays, normalize=False)
        rd.hdf5_to_dppo(h5, os.path.join(tmp, "converted"))
        back_h5 = rs.read_robomimic_hdf5(h5)
        back_direct = rs.read_dppo(os.path.join(tmp, "direct"))
        back_raw = rs.read_dppo(os.path.join(tmp, "raw"))
        keys = ("states", "actions", "rewards", "terminals", "traj_lengths")
        check(all(np.array_equal(back_h5[k], arrays[k]) for k in keys), "HDF5 -> arrays is exact")
        check(all(np.array_equal(back_raw[k], arrays[k]) for k in keys), "unnormalised train.npz -> arrays is exact")
        err = max(np.abs(back_direct[k] - arrays[k]).max() for k in ("states", "actions"))
        check(err < 1e-9 and all(np.array_equal(back_direct[k], arrays[k]) for k in keys[2:]),
              f"normalised train.npz -> arrays within {err:.1e}")

        def npz(sub, name):
            with np.load(os.path.join(tmp, sub, name)) as f:
                return {k: f[k] for k in f.files}

        same = True
        for name in ("train.npz", "normalization.npz"):
            a, b = npz("direct", name), npz("converted", name)
            same &= a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
        norm = npz("direct", "normalization.npz")
        check(same, "HDF5 -> DPPO converter writes the same files as writing DPPO directly")
        with np.load(os.path.join(tmp, "direct", "train.npz")) as a:
            st, ac = a["states"], a["actions"]
            check(st.dtype == np.float64 and a["terminals"].dtype == bool and not a["terminals"].any()
                  and int(a["traj_lengths"].sum()) == len(st),
                  "train.npz: float64 states, all-False terminals, lengths sum to N")
        pairs = (("obs_min", "obs_max"), ("action_min", "action_max"))
        holds0 = all(np.all(norm[lo] <= 0) and np.all(norm[hi] >= 0) for lo, hi in pairs)
        check(holds0, "normalization.npz: every range holds 0 (DPPO starts min/max at 0)")
        check(st.min() >= -1 - 1e-12 and st.max() <= 1 and ac.min() >= -1 - 1e-12 and ac.max() <= 1,
              "normalised states and actions lie in [-1, 1]")
        # A zero-range dimension (none in these demos) must become -1: a constant-zero column shows it.
        synth = dict(arrays, states=np.hstack([arrays["states"], np.zeros((len(st), 1))]))
        rd.write_dppo(os.path.join(tmp, "synth"), synth)
        with np.load(os.path.join(tmp, "synth", "train.npz")) as a:
            check(np.all(a["states"][:, -1] == -1), "a zero-range state dimension maps to -1")
        with h5py.File(h5, "r") as f:
            d = f["data"]
            env_args = json.loads(d.attrs["env_args"])
            demo0 = d["demo_0"]
            ok = (int(d.attrs["total"]) == len(arrays["states"]) and env_args["env_name"] == "Lift" and env_args["type"] == 1
                  and int(demo0.attrs["num_samples"]) == len(demos[0]["actions"]) and len(demo0.attrs["model_file"]) > 1000
                  and demo0["states"].shape[0] == demo0["actions"].shape[0]
                  and np.array_equal(demo0["next_obs/object"][:-1], demo0["obs/object"][1:])
                  and demo0["dones"][-1] == 1)
            check(ok, "HDF5: total, env_args, num_samples, model_file, states, next_obs shifted by one, last done 1")
            fact(f"HDF5 demo_0 obs keys: {sorted(demo0['obs'].keys())}")
        fact(f"{len(demos)} demos, {len(arrays['states'])} transitions; files: HDF5 {os.path.getsize(h5) / 1e6:.1f} MB, "
             f"train.npz {os.path.getsize(os.path.join(tmp, 'direct', 'train.npz')) / 1e3:.0f} kB")
    # The HDF5 replays in robosuite: set a recorded state, and the observation is the recorded one, up to the
    # last substep's motion (a step's observation holds body poses MuJoCo computed before that substep's
    # integration, as mj_step does in 1.4.1 too; set_state + forward computes them after).
    slot = rd._slot(task)
    worst = 0.0
    for d in demos[:2]:
        for t in range(0, len(d["actions"]), 5):
            slot.env.sim.set_state_from_flattened(d["states"][t])
            slot.env.sim.forward()
            raw = slot.env._get_observations(force_update=True)
            worst = max(worst, float(np.abs(slot.observe(raw) - np.hstack([d["obs"][k][t] for k in slot.keys])).max()))
    check(worst < 2e-3, f"recorded MuJoCo states reproduce the recorded observations within {worst:.1e} (one 2 ms substep)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10, help="episodes per demonstrator dial")
    ap.add_argument("--quick", action="store_true", help="4 episodes per dial, fewer timed chunks")
    a = ap.parse_args()
    n = 4 if a.quick else a.n
    t0 = time.time()
    print(json.dumps(rs.versions()))
    widths()
    object_layout()
    errors()
    determinism()
    criterion()
    timing(10 if a.quick else 20)
    memory()
    kept = dials(n)
    roundtrip(kept[("lift", 0.5, 0.0)])
    print(f"\n{len(failures)} failed check(s) in {time.time() - t0:.0f} s"
          + (": " + "; ".join(failures) if failures else ""))
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
