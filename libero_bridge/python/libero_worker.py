"""The Python half of a robofft LIBERO worker process.

A worker is the `robofft` binary itself (hidden worker subcommand) embedding this interpreter; the generic Rust
side owns the protocol and calls the functions below by name. Every function returns plain Python values and
numpy arrays; the camera images travel as the reply's blob (the `_blob` entry). Images are returned exactly as robosuite renders them (OpenGL orientation); the 180° rotation that
openpi applies happens on the Rust side, so the raw frame stays available to tests.

Conventions follow openpi's `examples/libero/main.py`: OffScreenRenderEnv with square cameras, `reset()` then
`set_init_state(init_states[i])`, then `num_steps_wait` no-op steps with the gripper open. One difference, on
purpose: LIBERO's `env.seed` seeds numpy's global RNG, from which every hard reset re-places the *fixtures*
(cabinet, stove, ...), which the init states do not cover. openpi seeds once per task, so its layouts depend
on the order of the episodes; here each reset is seeded from (seed, task, init state), so an episode looks the
same whichever worker runs it and whatever ran before.
"""

import os
import time

import numpy as np

from libero.libero import benchmark, get_libero_path
from libero.libero.envs import OffScreenRenderEnv

NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")

_suites = {}
_slots = {}


def versions():
    import mujoco
    import robosuite

    return {
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
        "robosuite": robosuite.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        "pid": os.getpid(),
    }


def _suite(name):
    if name not in _suites:
        suites = benchmark.get_benchmark_dict()
        if name not in suites:
            raise ValueError(f"unknown LIBERO suite {name!r}; known: {sorted(suites)}")
        _suites[name] = suites[name]()
    return _suites[name]


def describe_suite(name):
    s = _suite(name)
    tasks = []
    for i in range(s.get_num_tasks()):
        t = s.get_task(i)
        tasks.append({"name": t.name, "language": t.language, "num_init_states": int(len(s.get_task_init_states(i)))})
    return tasks


class Slot:
    """One environment: a LIBERO task built once and reset from the benchmark's fixed init states."""

    def __init__(self, suite, task_id, resolution, fast_render):
        s = _suite(suite)
        if not 0 <= task_id < s.get_num_tasks():
            raise ValueError(f"{suite} has tasks 0..{s.get_num_tasks() - 1}, not {task_id}")
        task = s.get_task(task_id)
        bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
        self.key = (suite, task_id, resolution, fast_render)
        self.language = task.language
        self.init_states = s.get_task_init_states(task_id)
        self.fast_render = fast_render
        self.env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=resolution, camera_widths=resolution)
        self.obs = None

    def apply_render_settings(self):
        # Shadows, reflections and MSAA are most of llvmpipe's render time. They are model/context settings,
        # and robosuite's hard reset rebuilds both, so this runs after every reset.
        if not self.fast_render:
            return
        import mujoco

        sim = self.env.sim
        m = sim.model._model
        m.light_castshadow[:] = 0
        m.mat_reflectance[:] = 0
        if m.vis.quality.offsamples != 0:
            m.vis.quality.offsamples = 0
            ctx = getattr(sim, "_render_context_offscreen", None)
            if ctx is not None:
                ctx.con.free()
                ctx.con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)

    def reset(self, init_state, num_steps_wait, seed):
        if not 0 <= init_state < len(self.init_states):
            raise ValueError(f"init state {init_state} out of range: the task has {len(self.init_states)}")
        self.env.seed(seed)
        self.env.reset()
        self.apply_render_settings()
        obs = self.env.set_init_state(self.init_states[init_state])
        for _ in range(num_steps_wait):
            obs, _, _, _ = self.env.step(NOOP)
        self.obs = obs
        return obs

    def step(self, action):
        t0 = time.perf_counter()
        obs, reward, done, _ = self.env.step(list(action))
        self.obs = obs
        return obs, float(reward), bool(done), time.perf_counter() - t0

    def close(self):
        try:
            self.env.close()
        except Exception:
            pass


def _pack(obs):
    """The parts of robosuite's observation the policy uses, as contiguous arrays."""
    images = [np.ascontiguousarray(obs[c], dtype=np.uint8) for c in CAMERAS]
    return {
        "_blob": images,
        "eef_pos": np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
        "eef_quat": np.asarray(obs["robot0_eef_quat"], dtype=np.float64),
        "gripper_qpos": np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
    }


def reset(slot, suite, task_id, init_state, num_steps_wait, resolution, seed, fast_render):
    key = (suite, task_id, resolution, fast_render)
    s = _slots.get(slot)
    if s is None or s.key != key:
        if s is not None:
            s.close()
            del _slots[slot]
        s = _slots[slot] = Slot(suite, task_id, resolution, fast_render)
    episode_seed = (seed * 1_000_003 + task_id * 1_009 + init_state) % 2**32
    out = _pack(s.reset(init_state, num_steps_wait, episode_seed))
    out["language"] = s.language
    return out


def step(slot, action):
    obs, reward, done, seconds = _slots[slot].step(action)
    out = _pack(obs)
    out.update(reward=reward, done=done, success=bool(_slots[slot].env.check_success()), python_seconds=seconds)
    return out


def close(slot):
    """Drops a slot's env (after a Python error leaves it in an unknown state)."""
    s = _slots.pop(slot, None)
    if s is not None:
        s.close()


# ---- inspection hooks, used by the integration tests ------------------------------------------------------

def raw_state(slot):
    """robosuite's own values for the last observation, with robosuite's quat→axis-angle as the reference."""
    import robosuite.utils.transform_utils as T

    o = _slots[slot].obs
    return {
        "eef_pos": o["robot0_eef_pos"].tolist(),
        "eef_quat": o["robot0_eef_quat"].tolist(),
        "axis_angle": T.quat2axisangle(o["robot0_eef_quat"].copy()).tolist(),
        "gripper_qpos": o["robot0_gripper_qpos"].tolist(),
    }


def place_object(slot, obj, target, dz):
    """Teleports `obj` (its free joint) to `dz` above `target`'s body, at rest: a state that satisfies
    goals such as In(obj, target_region), for checking success detection without a policy."""
    s = _slots[slot]
    sim = s.env.sim
    j = sim.model.joint_name2id(f"{obj}_joint0")
    qadr, vadr = sim.model.jnt_qposadr[j], sim.model.jnt_dofadr[j]
    goal = np.array(sim.data.body_xpos[sim.model.body_name2id(f"{target}_main")])
    sim.data.qpos[qadr:qadr + 3] = goal + np.array([0.0, 0.0, dz])
    sim.data.qvel[vadr:vadr + 6] = 0.0
    sim.forward()
    return goal.tolist()


def goal_state(slot):
    return [list(map(str, g)) for g in _slots[slot].env.env.parsed_problem["goal_state"]]
