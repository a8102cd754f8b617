"""The Python half of a robofft Robomimic worker: robomimic's four state-only tasks on robosuite 1.5, with DPPO's
conventions (irom-lab/dppo: env/gym_utils/wrapper/robomimic_lowdim.py, env/gym_utils/wrapper/multi_step.py,
cfg/robomimic/finetune/*/ft_ppo_diffusion_mlp.yaml, cfg/robomimic/env_meta/*.json).

A worker is the `robofft` binary (hidden worker subcommand) embedding this interpreter, from .venv-robomimic
(scripts/setup_robomimic.sh); the generic Rust side calls the module-level functions below by name with JSON
arguments, and numpy arrays in the replies cross as JSON lists of exact float64 values. One process holds several
environments ("slots"): a process with one env is ~0.74 GB resident (Transport ~0.97 GB), each further env only
~0.13 GB (Transport ~0.23 GB). Observations and actions are RAW (robosuite's units): normalisation belongs to the
policy bundle. Nothing here renders; MUJOCO_GL may stay unset.

Tasks (`task` argument)
-----------------------
  task        robosuite env        robots                  obs  action  act_steps  max_episode_steps
  "lift"      Lift                 Panda                   19   7       4          300
  "can"       PickPlaceCan         Panda                   23   7       4          300
  "square"    NutAssemblySquare    Panda                   23   7       4          400
  "transport" TwoArmTransport      Panda, Panda (opposed)  59   14      8          800
The observation is the concatenation, in DPPO's order, of robot0_eef_pos (3), robot0_eef_quat (4, xyzw),
robot0_gripper_qpos (2), [transport: robot1_eef_pos, robot1_eef_quat, robot1_gripper_qpos], object (10 / 14 / 14 /
41). "object" is robosuite 1.4.1's "object-state" (the layout of robomimic's v141 datasets, which DPPO trained
on), rebuilt from robosuite 1.5's observables because 1.5 reorders it; OBJECT_LAYOUT lists its parts. An action is
OSC_POSE per arm: 3 position deltas (x0.05 m), 3 axis-angle rotation deltas (x0.5 rad), both in the WORLD frame,
then the gripper (-1 open, +1 closed); transport is robot0's 7 then robot1's 7. robosuite clips each number to
[-1, 1]. `act_steps` / `max_episode_steps` are DPPO's chunk length and episode cap; the cap counts LOW-LEVEL env
steps (DPPO's MultiStep counts executed actions), so Lift gets 75 chunks of 4.

Environment settings (DPPO's env_meta): control_freq 20 Hz (25 MuJoCo substeps of 2 ms), reward_shaping False
(sparse: 1.0 on a success step, else 0.0), ignore_done True (robosuite never ends an episode: the cap here does),
use_object_obs True, no renderer, no camera, hard_reset False (DPPO sets env.env.hard_reset = False), robosuite
1.5's lite_physics default (True).

Functions
---------
versions() -> {"numpy", "mujoco", "robosuite", "module": "robomimic_sim", "api": 1, "pid"}
    Called at the handshake.

describe(task) -> {"task", "env_name", "robots": [str], "obs_dim", "action_dim", "act_steps",
        "max_episode_steps", "low_dim_keys": [str], "key_dims": [int], "control_freq": 20,
        "object_layout": [str]}
    The table above for one task, from constants (builds nothing); key_dims are the widths of low_dim_keys.

reset(slot, task, seed, episode=0) -> {
        "obs": float64[obs_dim], "steps": 0, "max_episode_steps": int, "act_steps": int,
        "episode_seed": int, "built": bool, "python_seconds": float}
    Starts an episode of `task` in `slot` (any int). The slot's env is built on its first reset and rebuilt when
    the task changes ("built" says so; a build takes 0.5-4 s, a reset a few ms). Every env is built with the
    same fixed robosuite seed (BUILD_SEED: it fixes model-time draws such as Lift's cube size), then its random
    generator is reseeded in place from (seed, episode) before each reset, so the episode (placements, the
    robot's initial joint noise) is the same whichever worker or slot runs it and whatever ran there before.
    seed and episode are ints >= 0; "episode_seed" is the derived 32-bit value,
    numpy.random.SeedSequence([seed, episode]).generate_state(1)[0]. "obs" is the first observation.

step(slot, actions) -> {
        "obs": float64[obs_dim], "rewards": float64[executed], "executed": int, "steps": int,
        "success": bool, "episode_success": bool, "truncated": bool, "python_seconds": float}
    Executes a chunk: `actions` is a list of H actions (each a list of action_dim numbers; one flat action is
    taken as H = 1), run one after another like DPPO's MultiStep wrapper. "obs" is the observation after the last
    executed action; "rewards" the per-step sparse rewards; "steps" the episode's low-level step count so far.
    The chunk that makes "steps" reach max_episode_steps ends the episode: "truncated" is True, and the actions
    past the cap are not executed ("executed" < H when H does not divide the cap; DPPO's caps are multiples of
    its act_steps); a further step before the next reset is an error. "success" is DPPO's criterion for this chunk:
    sum(rewards) / H >= 1 (train_ppo_diffusion_agent.py: max over chunks of the summed chunk reward / act_steps >=
    best_reward_threshold_for_success = 1), i.e. all H actions were executed and every one was rewarded; an episode
    succeeded when some chunk did ("episode_success" accumulates it). As in DPPO, success does not end the episode.

close(slot) -> None
    Drops a slot's env (e.g. after a Python error left it in an unknown state). Unknown slots are ignored.

process_info() -> {"pid", "rss_bytes", "slots": {str(slot): task}}
    The process's resident memory (from /proc/self/statm) and what each slot holds.

Errors are Python exceptions (ValueError) whose message names the bad value: an unknown task, a slot never reset,
an action of the wrong width, a non-finite number, a step after truncation.
"""

import json
import os
import time

import numpy as np

# Every env is built with this robosuite seed, whatever the caller's seed: building draws model properties
# (Lift's cube size, 0.020-0.022 m) from the env's generator, and with hard_reset False they stay for the env's
# lifetime, so equal builds everywhere are what make an episode independent of the worker that runs it.
BUILD_SEED = 0

# DPPO's cfg/robomimic/env_meta/*.json controller (a robosuite 1.4.1 OSC_POSE dict), in robosuite 1.5's names:
# damping -> damping_ratio, damping_limits -> damping_ratio_limits, control_delta True -> input_type "delta".
# input_ref_frame "world": 1.4.1's OSC applied deltas in the world frame; 1.5 defaults to the robot's base frame,
# which is the same for the single-arm tasks (base rotation identity) but not for Transport's opposed arms, whose
# bases are rotated by +-90 degrees about z.
OSC_POSE = {
    "type": "OSC_POSE",
    "input_max": 1,
    "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
    "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150,
    "damping_ratio": 1,
    "impedance_mode": "fixed",
    "kp_limits": [0, 300],
    "damping_ratio_limits": [0, 10],
    "position_limits": None,
    "orientation_limits": None,
    "uncouple_pos_ori": True,
    "input_type": "delta",
    "input_ref_frame": "world",
    "interpolation": None,
    "ramp_ratio": 0.2,
}

# DPPO's env_meta kwargs, less the controller and the camera settings that only matter with a renderer.
ENV_KWARGS = {
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "ignore_done": True,
    "use_object_obs": True,
    "use_camera_obs": False,
    "control_freq": 20,
    "reward_shaping": False,
}

ROBOT_KEYS = ("eef_pos", "eef_quat", "gripper_qpos")


def _task(env_name, n_robots, obs_dim, act_steps, max_episode_steps, **extra):
    keys = [f"robot{r}_{k}" for r in range(n_robots) for k in ROBOT_KEYS] + ["object"]
    return {
        "env_name": env_name,
        "robots": ["Panda"] * n_robots,
        "obs_dim": obs_dim,
        "action_dim": 7 * n_robots,
        "act_steps": act_steps,
        "max_episode_steps": max_episode_steps,
        "low_dim_keys": keys,
        "extra_kwargs": extra,
    }


# DPPO's cfg/robomimic/finetune/<task>/ft_ppo_diffusion_mlp.yaml: obs_dim, act_steps, env.max_episode_steps;
# low_dim_keys from the same files' robomimic_lowdim wrapper.
TASKS = {
    "lift": _task("Lift", 1, 19, 4, 300),
    "can": _task("PickPlaceCan", 1, 23, 4, 300),
    "square": _task("NutAssemblySquare", 1, 23, 4, 400),
    "transport": _task("TwoArmTransport", 2, 59, 8, 800, env_configuration="single-arm-opposed"),
}

# The "object" vector of each task as robosuite 1.4.1 built its "object-state" (checked against the 1.4.1 wheel's
# environments/manipulation/*.py), which is what robomimic's v141 datasets, and so DPPO's normalisation and
# policies, hold. robosuite 1.5 changed it: Lift's gripper_to_cube_pos is cube - eef (1.4.1: eef - cube); Can and
# Square put the object-to-eef pose first, and compute it before the object's own pose in each update, so it lags
# one control step (and is zero right after a reset); Transport moved its two contact flags before the
# gripper-relative vectors. So the vector is rebuilt here from 1.5's individual, current observables.
OBJECT_LAYOUT = {
    "lift": ["cube_pos", "cube_quat", "gripper_to_cube_pos (eef - cube)"],
    "can": ["Can_pos", "Can_quat", "Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat"],
    "square": ["SquareNut_pos", "SquareNut_quat", "SquareNut_to_robot0_eef_pos", "SquareNut_to_robot0_eef_quat"],
    "transport": ["payload_pos", "payload_quat", "trash_pos", "trash_quat", "lid_handle_pos", "lid_handle_quat",
                  "target_bin_pos", "trash_bin_pos", "gripper0_to_payload", "gripper0_to_lid_handle",
                  "gripper1_to_payload", "gripper1_to_trash", "payload_in_target_bin", "trash_in_trash_bin"],
}
_GRIPPER_FRAME_OBJECT = {"can": "Can", "square": "SquareNut"}


def pose_in_gripper(obj_pos, obj_quat, eef_pos, eef_quat):
    """An object's pose in the gripper frame as robosuite 1.4.1 computed it (eef_pos is the grip site, eef_quat
    the hand body, both xyzw quaternions): returns (pos[3], quat[4] xyzw)."""
    import robosuite.utils.transform_utils as T

    world_in_gripper = T.pose_inv(T.pose2mat((eef_pos, eef_quat)))
    return T.mat2pose(T.pose_in_A_to_pose_in_B(T.pose2mat((obj_pos, obj_quat)), world_in_gripper))


def object_v141(task, raw):
    """robosuite 1.4.1's "object-state" for `task`, from a robosuite 1.5 observation dict `raw`."""
    if task == "lift":
        parts = [raw["cube_pos"], raw["cube_quat"], raw["robot0_eef_pos"] - raw["cube_pos"]]
    elif task in _GRIPPER_FRAME_OBJECT:
        name = _GRIPPER_FRAME_OBJECT[task]
        pos, quat = raw[f"{name}_pos"], raw[f"{name}_quat"]
        rel_pos, rel_quat = pose_in_gripper(pos, quat, raw["robot0_eef_pos"], raw["robot0_eef_quat"])
        parts = [pos, quat, rel_pos, rel_quat]
    elif task == "transport":
        parts = [np.atleast_1d(np.asarray(raw[k], dtype=np.float64)) for k in OBJECT_LAYOUT["transport"]]
    else:
        raise ValueError(f"unknown Robomimic task {task!r}; known: {sorted(TASKS)}")
    return np.concatenate(parts).astype(np.float64, copy=False)


_slots = {}


def versions():
    import mujoco
    import robosuite

    return {
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
        "robosuite": robosuite.__version__,
        "module": "robomimic_sim",
        "api": 1,
        "pid": os.getpid(),
    }


def task_spec(task):
    if task not in TASKS:
        raise ValueError(f"unknown Robomimic task {task!r}; known: {sorted(TASKS)}")
    return TASKS[task]


def _key_dim(key):
    if key == "object":
        return None
    return {"eef_pos": 3, "eef_quat": 4, "gripper_qpos": 2}[key.split("_", 1)[1]]


def describe(task):
    t = task_spec(task)
    dims = [_key_dim(k) for k in t["low_dim_keys"]]
    dims[-1] = t["obs_dim"] - sum(dims[:-1])
    return {
        "task": task,
        "env_name": t["env_name"],
        "robots": list(t["robots"]),
        "obs_dim": t["obs_dim"],
        "action_dim": t["action_dim"],
        "act_steps": t["act_steps"],
        "max_episode_steps": t["max_episode_steps"],
        "low_dim_keys": list(t["low_dim_keys"]),
        "key_dims": dims,
        "control_freq": ENV_KWARGS["control_freq"],
        "object_layout": list(OBJECT_LAYOUT[task]),
    }


def controller_configs(task):
    """One robosuite-1.5 composite controller config per robot, built the way robosuite converts a 1.4 config
    (refactor_composite_controller_config: the Panda's default BASIC composite with our arm dict and a GRIP
    gripper)."""
    import copy

    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    robots = task_spec(task)["robots"]
    return [refactor_composite_controller_config(copy.deepcopy(OSC_POSE), "Panda", ["right"]) for _ in robots]


def env_kwargs(task):
    """Everything robosuite.make gets for `task` (JSON-serialisable: also written into the HDF5's env_args)."""
    t = task_spec(task)
    kw = dict(ENV_KWARGS, robots=list(t["robots"]), controller_configs=controller_configs(task), **t["extra_kwargs"])
    return kw


def make_env(task):
    import robosuite

    env = robosuite.make(task_spec(task)["env_name"], seed=BUILD_SEED, **env_kwargs(task))
    # DPPO: "Robosuite's hard reset causes excessive memory consumption. Disabled to run more envs."
    env.hard_reset = False
    return env


def episode_seed(seed, episode):
    for name, v in (("seed", seed), ("episode", episode)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{name} must be an int >= 0, not {v!r}")
    # SeedSequence mixes the pair well and is defined by numpy, the same in every process.
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class Slot:
    """One robosuite env and the episode it is running."""

    def __init__(self, task):
        spec = task_spec(task)
        self.task = task
        self.keys = spec["low_dim_keys"]
        self.obs_dim = spec["obs_dim"]
        self.action_dim = spec["action_dim"]
        self.max_steps = spec["max_episode_steps"]
        self.env = make_env(task)
        self.raw = None
        self.steps = None  # None until the first reset
        self.episode_success = False

    def observe(self, raw):
        # DPPO concatenates robomimic's keys in order; robomimic's "object" is robosuite's "object-state", in
        # the 1.4.1 layout its datasets were recorded with (see object_v141).
        parts = [object_v141(self.task, raw) if k == "object" else raw[k] for k in self.keys]
        obs = np.concatenate(parts).astype(np.float64, copy=False)
        if obs.shape != (self.obs_dim,):
            raise RuntimeError(f"{self.task}: observation has {obs.shape[0]} numbers, expected {self.obs_dim}")
        return obs

    def reset(self, seed, episode):
        es = episode_seed(seed, episode)
        # Reseed in place: the placement samplers and robots hold references to this very generator.
        self.env.rng.bit_generator.state = np.random.default_rng(es).bit_generator.state
        self.raw = self.env.reset()
        self.steps = 0
        self.episode_success = False
        return self.observe(self.raw), es

    def check_action(self, a, i):
        if a.ndim != 1 or a.shape != (self.action_dim,):
            raise ValueError(f"action {i} has {a.size} numbers; task {self.task!r} takes {self.action_dim}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {i} has a non-finite number: {a.tolist()}")

    def step_one(self, a):
        """One low-level step of an already-checked action; returns the reward."""
        self.raw, reward, _, _ = self.env.step(a)
        self.steps += 1
        return float(reward)

    def step(self, actions):
        if self.steps is None:
            raise ValueError(f"slot holds task {self.task!r} but was never reset")
        if self.steps >= self.max_steps:
            raise ValueError(f"the episode already reached its cap of {self.max_steps} steps: reset the slot first")
        if not isinstance(actions, (list, tuple, np.ndarray)) or len(actions) == 0:
            raise ValueError(f"actions must be a non-empty list of actions, not {actions!r}")
        if np.ndim(actions[0]) == 0:  # one flat action: a chunk of one
            actions = [actions]
        # Each action is checked on its own, so that a ragged chunk is reported by the action at fault.
        chunk = []
        for i, a in enumerate(actions):
            a = np.asarray(a, dtype=np.float64)
            self.check_action(a, i)
            chunk.append(a)
        chunk = np.stack(chunk)
        rewards = []
        for a in chunk:
            if self.steps >= self.max_steps:
                break
            rewards.append(self.step_one(a))
        rewards = np.asarray(rewards, dtype=np.float64)
        # DPPO: np.max(chunk reward sums) / act_steps >= 1, with the chunk's rewards summed (MultiStep "sum").
        success = bool(np.sum(rewards) / chunk.shape[0] >= 1.0)
        self.episode_success |= success
        return {
            "obs": self.observe(self.raw),
            "rewards": rewards,
            "executed": int(rewards.shape[0]),
            "steps": self.steps,
            "success": success,
            "episode_success": self.episode_success,
            "truncated": self.steps >= self.max_steps,
        }

    def close(self):
        try:
            self.env.close()
        except Exception:
            pass


def _slot(slot):
    s = _slots.get(slot)
    if s is None:
        raise ValueError(f"slot {slot!r} was never reset (live slots: {sorted(_slots)})")
    return s


def get_slot(slot, task):
    """The slot's env for `task`, built (or rebuilt for another task) as needed; returns (Slot, built)."""
    task_spec(task)
    s = _slots.get(slot)
    if s is not None and s.task == task:
        return s, False
    if s is not None:
        s.close()
        del _slots[slot]
    s = _slots[slot] = Slot(task)
    return s, True


def reset(slot, task, seed, episode=0):
    t0 = time.perf_counter()
    s, built = get_slot(slot, task)
    obs, es = s.reset(seed, episode)
    return {
        "obs": obs,
        "steps": 0,
        "max_episode_steps": s.max_steps,
        "act_steps": TASKS[task]["act_steps"],
        "episode_seed": es,
        "built": built,
        "python_seconds": time.perf_counter() - t0,
    }


def step(slot, actions):
    t0 = time.perf_counter()
    out = _slot(slot).step(actions)
    out["python_seconds"] = time.perf_counter() - t0
    return out


def close(slot):
    s = _slots.pop(slot, None)
    if s is not None:
        s.close()


def process_info():
    with open("/proc/self/statm") as f:
        rss_pages = int(f.read().split()[1])
    return {
        "pid": os.getpid(),
        "rss_bytes": rss_pages * os.sysconf("SC_PAGE_SIZE"),
        "slots": {str(k): s.task for k, s in _slots.items()},
    }


# ---- datasets: the two layouts users hold (robomimic_demos.py writes both) ------------------------------------

def _unscale(y, lo, hi):
    return (y + 1) / 2 * (hi - lo + 1e-6) + lo


def read_dppo(out_dir, normalized=None):
    """train.npz as raw arrays (the keys of demo_arrays). `normalized` None: the states are scaled exactly when a
    normalization.npz lies beside (DPPO writes one only with --normalize); they are then unscaled with it, and
    the min/max come back too under "normalization"."""
    with np.load(os.path.join(out_dir, "train.npz")) as f:
        out = {k: f[k] for k in ("states", "actions", "rewards", "terminals", "traj_lengths")}
    norm_path = os.path.join(out_dir, "normalization.npz")
    if normalized is None:
        normalized = os.path.exists(norm_path)
    if normalized:
        with np.load(norm_path) as f:
            norm = {k: f[k] for k in ("obs_min", "obs_max", "action_min", "action_max")}
        out["states"] = _unscale(out["states"], norm["obs_min"], norm["obs_max"])
        out["actions"] = _unscale(out["actions"], norm["action_min"], norm["action_max"])
        out["normalization"] = norm
    return out


def read_robomimic_hdf5(path, low_dim_keys=None):
    """A robomimic low-dim HDF5 as DPPO's raw arrays (the keys of demo_arrays), the way DPPO's
    process_robomimic_dataset.py reads it: demos in numeric order, lengths from num_samples, states the hstack
    of the low-dim keys (default: DPPO's, with robot1's when the file's env is TwoArmTransport). Also returns
    "env_args" (the parsed JSON)."""
    import h5py

    with h5py.File(path, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        if low_dim_keys is None:
            task = next((t for t, s in TASKS.items() if s["env_name"] == env_args["env_name"]), None)
            if task is None:
                raise ValueError(f"{path}: env {env_args['env_name']!r} is none of {sorted(TASKS)}; pass low_dim_keys")
            low_dim_keys = TASKS[task]["low_dim_keys"]
        demos = sorted(f["data"].keys(), key=lambda name: int(name[5:]))
        states, actions, rewards, lengths = [], [], [], []
        for name in demos:
            g = f["data"][name]
            lengths.append(int(g.attrs["num_samples"]))
            states.append(np.hstack([g[f"obs/{k}"][()] for k in low_dim_keys]))
            actions.append(g["actions"][()])
            rewards.append(g["rewards"][()])
    return {
        "states": np.concatenate(states),
        "actions": np.concatenate(actions),
        "rewards": np.concatenate(rewards).astype(np.float64),
        "terminals": np.zeros(sum(lengths), dtype=bool),
        "traj_lengths": np.array(lengths, dtype=np.int64),
        "env_args": env_args,
    }


def read_dataset(path, task):
    """A demonstration set of `task` for robofft's behaviour cloning: DPPO's layout (a directory with train.npz, and
    normalization.npz when its states are scaled) or robomimic's low-dim HDF5 (a file). Returns {"layout": "dppo" |
    "robomimic", "n", "obs_dim", "action_dim", "traj_lengths": [int], "normalization": {obs_min, obs_max,
    action_min, action_max} (DPPO's file, when there is one) or None, "_blob": [states, actions] as little-endian
    float64 bytes, raw (unscaled) values, row-major [n, obs_dim] and [n, action_dim]}. Every problem is a
    ValueError naming the file and the value: an unknown task, a missing or unreadable file, a width that is not
    the task's, lengths that do not add up, a non-finite number."""
    spec = task_spec(task)
    if not isinstance(path, str) or not path:
        raise ValueError(f"the dataset path must be a non-empty string, not {path!r}")
    if os.path.isdir(path):
        if not os.path.isfile(os.path.join(path, "train.npz")):
            raise ValueError(f"{path} is a directory without train.npz (DPPO's layout: train.npz [+ normalization.npz])")
        layout, where = "dppo", os.path.join(path, "train.npz")
        try:
            arrays = read_dppo(path)
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{where}: not DPPO's layout (states, actions, rewards, terminals, traj_lengths): {e}") from None
    elif os.path.isfile(path):
        layout, where = "robomimic", path
        try:
            import h5py  # noqa: F401

            arrays = read_robomimic_hdf5(path, spec["low_dim_keys"])
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise ValueError(f"{path}: not a robomimic low-dim HDF5 with {task}'s keys {spec['low_dim_keys']} (data/demo_N/obs/<key>, actions): {e}") from None
        env_name = arrays.get("env_args", {}).get("env_name")
        if env_name is not None and env_name != spec["env_name"]:
            raise ValueError(f"{path} was recorded on robosuite's {env_name}, task {task!r} is {spec['env_name']}")
    else:
        raise ValueError(f"dataset {path} does not exist (give DPPO's directory with train.npz, or a robomimic .hdf5 file)")
    states, actions = np.asarray(arrays["states"], dtype=np.float64), np.asarray(arrays["actions"], dtype=np.float64)
    lengths = [int(x) for x in np.asarray(arrays["traj_lengths"]).reshape(-1)]
    for name, a, want in (("states", states, spec["obs_dim"]), ("actions", actions, spec["action_dim"])):
        if a.ndim != 2 or a.shape[1] != want:
            raise ValueError(f"{where}: {name} are {list(a.shape)} wide, Robomimic {task} has {want} (a dataset of another task?)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: {name} hold a non-finite number")
    if states.shape[0] != actions.shape[0] or sum(lengths) != states.shape[0] or any(n <= 0 for n in lengths):
        raise ValueError(f"{where}: {states.shape[0]} states, {actions.shape[0]} actions and trajectory lengths summing to {sum(lengths)} disagree")
    norm = arrays.get("normalization")
    return {
        "layout": layout,
        "n": int(states.shape[0]),
        "obs_dim": spec["obs_dim"],
        "action_dim": spec["action_dim"],
        "traj_lengths": lengths,
        "normalization": None if norm is None else {k: np.asarray(v, dtype=np.float64).tolist() for k, v in norm.items()},
        "_blob": [states.astype("<f8").tobytes(), actions.astype("<f8").tobytes()],
    }


def env_args(task):
    """robomimic's env metadata for `task` (what its HDF5 files hold in data.attrs["env_args"])."""
    import robosuite

    return {
        "env_name": task_spec(task)["env_name"],
        "env_version": robosuite.__version__,
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_kwargs": env_kwargs(task),
    }


def env_args_json(task):
    return json.dumps(env_args(task), indent=4)
