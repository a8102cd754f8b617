"""Scripted demonstrations for robofft's Robomimic tasks, and the two dataset layouts users hold.

robomimic's human datasets cannot be downloaded here, so behaviour cloning starts from finite-state OSC_POSE
demonstrators (Lift, Can, Square, Transport) run on the same envs as the simulator (robomimic_sim.Slot, so the same
seeding, controller and observation vector). An imperfection dial makes them as good as a behaviour-cloned start
should be:
  p_bad  the fraction of deliberately bad episodes (chosen per episode): a grasp 4-6 cm off the object, or a drop
         soon after the grasp (Lift: just before the lift; Can, Square, Transport: early in the carry; Transport's
         dial acts on robot0's hammer grasp);
  sigma  Gaussian noise on the six arm numbers of every action, each arm's (then clipped to [-1, 1]); the recorded
         action is the one executed.
The demonstrators hold the initial gripper orientation (a small rotation correction) so that noise on the rotation
numbers does not accumulate; without noise they barely move the rotation numbers.

A demonstration ends when its script is done: a few chunks after the task succeeds, or after the last phase of a
failed attempt, or at the task's episode cap (robomimic_sim.TASKS). An episode is the same for the same
(task, seed, episode, dial), whichever process records it.

Layouts (both written from the same recorded arrays; readers return the same dict):
  DPPO      <dir>/train.npz {states [N, obs_dim], actions [N, action_dim], rewards [N], terminals [N] (all False),
            traj_lengths [n_demos]} and <dir>/normalization.npz {obs_min, obs_max, action_min, action_max}, as
            DPPO's script/dataset/process_robomimic_dataset.py --normalize writes them: min/max over all demos,
            started from 0 (so every range holds 0); states and actions stored scaled to [-1, 1] by
            2 (x - min) / (max - min + 1e-6) - 1 (a zero-range dimension becomes -1).
  robomimic one HDF5 file: data.attrs {total, env_args (JSON: env_name, env_version, type 1, env_kwargs)};
            data/demo_<i> with attrs {num_samples, model_file (the MJCF XML)} and datasets actions [T, A],
            rewards [T] (r after the action), dones [T] (robomimic's done_mode 2: 1 where the next state succeeds
            or at the last step), states [T, 1 + nq + nv] (flattened MuJoCo state before the action),
            obs/<key> and next_obs/<key> [T, d] for DPPO's low-dim keys ("object" in robosuite 1.4.1's layout)
            plus robot<r>_joint_pos, robot<r>_joint_vel, robot<r>_gripper_qvel.

Functions: record_demos, demo_arrays, write_dppo, write_robomimic_hdf5, hdf5_to_dppo; the readers of both layouts
are the simulator module's (robomimic_sim.read_dppo, read_robomimic_hdf5, read_dataset), which robofft calls. Run with the venv's python: `python robomimic_demos.py TASK N OUT_DIR [--seed S] [--p-bad P]
[--sigma S]` writes both layouts and robofft_demos.json (the dial and a summary), each file by one rename; it refuses,
before recording, a directory holding dataset files without that marker (a user's own) and any symlink there.
"""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import robomimic_sim as rs  # noqa: E402

OPEN, CLOSED = -1.0, 1.0
EXTRA_ROBOT_KEYS = ("joint_pos", "joint_vel", "gripper_qvel")


# ---- demonstrators ----------------------------------------------------------------------------------------------

class Script:
    """A finite-state demonstrator: each phase moves the grip site to a target with the gripper open or closed
    and ends on a condition. Position actions are proportional (the OSC goal is the target, up to 5 cm away);
    the rotation numbers hold the orientation the gripper had at reset."""

    hold_steps = 12  # steps kept after the task first succeeds: DPPO needs a whole rewarded chunk (4 or 8)

    def __init__(self, env, rng, bad):
        from scipy.spatial.transform import Rotation

        self.Rotation = Rotation
        self.env = env
        self.rng = rng
        self.bad = bad
        self.phase = 0
        self.phase_steps = 0  # steps already spent in the current phase
        self.entered = None  # the phase whose on_enter ran last
        self.done = False
        self.succeeded_steps = 0
        self.r0 = None
        # Where the grasp aims, relative to the object: a bad "offset" episode aims 4-6 cm off in a random
        # direction (the direction is drawn for every episode, so the rng stream is the same either way).
        angle = rng.uniform(0, 2 * np.pi)
        self.offset = np.zeros(3)
        if bad == "offset":
            self.offset[:2] = rng.uniform(0.04, 0.06) * np.array([np.cos(angle), np.sin(angle)])

    def move(self, raw, target, gripper, gain=1.0, arm=0):
        """The 7 action numbers of robot `arm`; its held orientation is self.r<arm> (self.r0, self.r1)."""
        eef = raw[f"robot{arm}_eef_pos"]
        a = np.zeros(7)
        a[:3] = np.clip(gain * (np.asarray(target) - eef) / 0.05, -1.0, 1.0)
        r = self.Rotation.from_quat(raw[f"robot{arm}_eef_quat"])  # xyzw, as scipy wants
        held = f"r{arm}"
        if getattr(self, held, None) is None:
            setattr(self, held, r)
        # OSC_POSE's rotation delta is applied in the world frame: goal = R(delta) @ R_now.
        a[3:6] = np.clip((getattr(self, held) * r.inv()).as_rotvec() / 0.5, -1.0, 1.0)
        a[6] = gripper
        return a

    def next_phase(self):
        self.phase += 1

    def on_enter(self, raw):
        """Called once as each phase starts, before its first action."""

    def count_success(self, success):
        """Ends the demonstration hold_steps rewarded steps after the task first succeeds."""
        if success:
            self.succeeded_steps += 1
            if self.succeeded_steps >= self.hold_steps:
                self.done = True

    def act(self, raw, success):
        self.count_success(success)
        if self.entered != self.phase:
            self.entered, self.phase_steps = self.phase, 0
            self.on_enter(raw)
        a = self.policy(raw)
        self.phase_steps += 1
        return a

    @staticmethod
    def near(raw, target, tol, arm=0):
        return bool(np.linalg.norm(raw[f"robot{arm}_eef_pos"] - np.asarray(target)) < tol)


class LiftScript(Script):
    """Above the cube, down, close, lift 15 cm. Bad: the grasp aims 4-6 cm off the cube, or the gripper opens
    again before the lift."""

    def policy(self, raw):
        cube = raw["cube_pos"] + self.offset
        if self.phase == 0:  # above the cube
            target = cube + [0, 0, 0.08]
            if self.near(raw, target, 0.01) or self.phase_steps > 60:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 1:  # down to the cube's centre
            target = cube + [0, 0, -0.005]
            if self.near(raw, target, 0.008) or self.phase_steps > 40:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 2:  # close in place (the Panda's fingers need ~10 steps)
            if self.phase_steps >= 12:
                self.lift_from = raw["robot0_eef_pos"].copy()
                self.next_phase()
            return self.move(raw, cube + [0, 0, -0.005], CLOSED)
        # lift; a bad "drop" lets go first (opening while lifting fast would still carry the cube past 4 cm)
        target = self.lift_from + [0, 0, 0.15]
        gripper = CLOSED
        if self.bad == "drop":
            gripper = OPEN
            if self.phase_steps < 10:
                target = self.lift_from
        if self.phase_steps > 50:
            self.done = True
        return self.move(raw, target, gripper)


class CanScript(Script):
    """Above the can, down, close, up, across to the can's compartment of the second bin, down, open, back up
    (PickPlace counts the can as placed only once the gripper is more than ~4.2 cm from it). Bad: the grasp
    aims 4-6 cm off, or the gripper opens early in the carry (above the first bin)."""

    carry_z = 1.05

    def __init__(self, env, rng, bad):
        super().__init__(env, rng, bad)
        self.goal = np.array(env.target_bin_placements[env.object_id])

    def policy(self, raw):
        can = raw["Can_pos"] + self.offset
        eef = raw["robot0_eef_pos"]
        if self.phase == 0:  # above the can
            target = can + [0, 0, 0.10]
            if self.near(raw, target, 0.01) or self.phase_steps > 60:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 1:  # down around it
            target = can + [0, 0, 0.0]
            if self.near(raw, target, 0.008) or self.phase_steps > 40:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 2:  # close
            if self.phase_steps >= 12:
                self.next_phase()
            return self.move(raw, can, CLOSED)
        if self.phase == 3:  # straight up, clear of the bin walls
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02 or self.phase_steps > 40:
                self.next_phase()
            return self.move(raw, target, CLOSED)
        if self.phase == 4:  # across, above the compartment
            target = np.array([self.goal[0], self.goal[1], self.carry_z])
            gripper = OPEN if self.bad == "drop" and self.phase_steps >= 2 else CLOSED
            if self.near(raw, target, 0.015) or self.phase_steps > 80:
                self.next_phase()
            return self.move(raw, target, gripper)
        if self.phase == 5:  # down until the can is low in the bin
            target = np.array([self.goal[0], self.goal[1], self.goal[2] + 0.10])
            if self.near(raw, target, 0.01) or self.phase_steps > 40:
                self.next_phase()
            return self.move(raw, target, OPEN if self.bad == "drop" else CLOSED)
        if self.phase == 6:  # open
            if self.phase_steps >= 10:
                self.next_phase()
            return self.move(raw, np.array([self.goal[0], self.goal[1], self.goal[2] + 0.10]), OPEN)
        # back up
        if self.phase_steps > 40:
            self.done = True
        return self.move(raw, np.array([self.goal[0], self.goal[1], self.carry_z]), OPEN)


def _yaw(R):
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _wrap(angle, period):
    """angle wrapped into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


class SquareScript(Script):
    """Turn the fingers across the nut's handle, grasp it, lift, turn the nut square to the peg (the hole's inner
    half-width 22.75 mm leaves 6.75 mm around the 16 mm peg when aligned), bring the nut's centre over the square
    peg, lower it around the peg, open, back up. Bad: the grasp aims 4-6 cm off, or the gripper opens early in
    the carry."""

    handle = np.array([0.062, 0.0, 0.0])  # on the handle (its site is at x 0.054; the ring ends at 0.044)
    carry_z = 1.02

    def __init__(self, env, rng, bad):
        super().__init__(env, rng, bad)
        self.peg = np.array(env.sim.data.body_xpos[env.peg1_body_id])

    def nut(self, raw):
        R = self.Rotation.from_quat(raw["SquareNut_quat"]).as_matrix()
        return raw["SquareNut_pos"], R

    def turn_by(self, raw, angle):
        """Aim the held orientation at the current one turned by `angle` about world z."""
        now = self.Rotation.from_quat(raw["robot0_eef_quat"])
        self.r0 = self.Rotation.from_euler("z", angle) * now

    def on_enter(self, raw):
        _, R = self.nut(raw)
        if self.phase == 0:  # turn the fingers (the hand's y axis) across the handle (the nut's y axis)
            hand = self.Rotation.from_quat(raw["robot0_eef_quat"]).as_matrix()
            self.turn_by(raw, _wrap(_yaw(R) + np.pi / 2 - float(np.arctan2(hand[1, 1], hand[0, 1])), np.pi))
        elif self.phase == 3:  # once held, square the nut to the peg's axes
            # The handle ends up pointing back or sideways, never away from the robot (+x): the grip would then
            # be ~0.3 m past the peg, at the edge of the Panda's reach. Of those, the smallest turn.
            yaw = _yaw(R)
            turns = [_wrap(final - yaw, 2 * np.pi) for final in (np.pi / 2, np.pi, -np.pi / 2)]
            self.turn_by(raw, min(turns, key=abs))

    def policy(self, raw):
        pos, R = self.nut(raw)
        handle = pos + R @ self.handle + self.offset
        eef = raw["robot0_eef_pos"]
        if self.phase == 0:  # above the handle, turning
            target = handle + [0, 0, 0.08]
            if (self.near(raw, target, 0.01) and self.phase_steps > 15) or self.phase_steps > 60:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 1:  # down to the handle
            target = handle + [0, 0, 0.0]
            if self.near(raw, target, 0.006) or self.phase_steps > 40:
                self.next_phase()
            return self.move(raw, target, OPEN)
        if self.phase == 2:  # close
            if self.phase_steps >= 12:
                self.next_phase()
            return self.move(raw, handle, CLOSED)
        if self.phase == 3:  # up, turning
            target = np.array([eef[0], eef[1], self.carry_z])
            if (abs(eef[2] - self.carry_z) < 0.02 and self.phase_steps > 15) or self.phase_steps > 50:
                self.next_phase()
            return self.move(raw, target, CLOSED)
        gripper = OPEN if self.bad == "drop" else CLOSED
        # Move the grip so that the nut's centre (not the grip) goes where it should.
        to_peg = self.peg[:2] - pos[:2]
        if self.phase == 4:  # the nut's centre above the peg
            target = np.array([eef[0] + to_peg[0], eef[1] + to_peg[1], self.carry_z])
            if np.linalg.norm(to_peg) < 0.004 or self.phase_steps > 100:
                self.next_phase()
            return self.move(raw, target, OPEN if self.bad == "drop" and self.phase_steps >= 2 else CLOSED)
        if self.phase == 5:  # down around the peg, still centring
            target = np.array([eef[0] + to_peg[0], eef[1] + to_peg[1], eef[2] - (pos[2] - 0.83)])
            if pos[2] < 0.84 or self.phase_steps > 60:
                self.next_phase()
            return self.move(raw, target, gripper, gain=0.6)
        if self.phase == 6:  # open
            if self.phase_steps >= 10:
                self.next_phase()
            return self.move(raw, eef, OPEN)
        if self.phase_steps > 30:
            self.done = True
        return self.move(raw, np.array([eef[0], eef[1], self.carry_z]), OPEN)


class TransportScript(Script):
    """TwoArmTransport ("single-arm-opposed", robosuite's "opposed"): robot0's base is at (0, -0.81, 0.912) facing +y,
    robot1's at (0, +0.81) facing -y. Table 0 (y -0.6..-0.3, top z 0.8) holds the start bin (centre x +0.2, y
    -0.45), lidded, with the hammer (the payload) lying in it, its handle within 30 degrees of the y axis and its
    head towards +y or -y at random; table 1 (y 0.3..0.6) holds the target bin (x -0.2) with the trash cube (4 cm)
    in it, and the trash bin (x +0.2). Bins are 0.3 x 0.3 x 0.15 (rims at z 0.95). Each bin is ~1.27 m from the
    other robot's base, beyond a Panda's reach (~0.8 m; at ~0.8 m the elbow straightens and the OSC stalls), and
    nothing lies between the tables: the hammer is handed over in the air, its centre at y ~-0.02, where each arm
    grips ~0.75 m from its base. Success (robosuite's _check_success) is contact of the hammer with the target
    bin's base and of the trash with the trash bin's base, both at once (sparse reward 1 while both hold).

    The two arms run their own phases side by side (robot1 finishes the trash while robot0 works on the lid):
      robot0: above the lid's handle, down, close, lift the lid 6 cm, carry it past table 0's +x end (x 0.58)
              and let it drop to the floor; above the hammer's handle on its -y side (fingers turned across the
              handle; 3 cm from the handle's centre, or up to 6.5 cm when the head is on that side, since the hand,
              0.2 m across the fingers, must clear the bin's -y wall), down slowly, close, lift midway between the
              bin's walls (an end dragging up a wall tilts the hammer in the grip), carry to the handover point (x 0)
              turning the handle along y; if it holds the hammer there, wait until robot1 has closed, then open and
              back off.
      robot1: above the trash cube (fingers turned square to it), down slowly, close, lift, across to the trash bin,
              down, open, up; wait at (0, 0.25, 1.1); once robot0 is at the handover point, above the handle's +y
              side (7.5 cm from the centre), down slowly, close; when robot0 has let go, back towards its base, the
              hammer's centre over the target bin, down until it is low in the bin, open, back up.
    Descents are slow and a grasp closes only once the arm is still: a fast descent drags robot1's grip sideways
    by up to 4 cm. A failed attempt (robot0 without the hammer or stalled short of the handover point, robot1
    without it after the handover) ends the demonstration there. Bad: robot0's hammer grasp aims 4-6 cm off, or
    robot0 opens early in the carry to the handover."""

    hold_steps = 16  # Transport's chunks are 8 steps: 16 rewarded steps hold one whole aligned chunk
    carry_z = 1.05
    above_z = 1.0  # approach height over a bin: its rim is at z 0.95
    lid_z = 1.04  # the lid's handle while robot0 carries the lid (it sits at 0.976)
    lid_x = 0.58  # where robot0 lets go of the lid: its near edge 3 cm past table 0's end
    # Where along the handle each arm grips, from the hammer's centre towards its own side (the handle ends, or the
    # head starts, at 0.10): robot0 close to the centre, since a grip further out brings its hand (0.2 m across
    # the fingers) onto the start bin's -y wall; robot1 far enough out that the hands (~6.5 cm thick along the
    # handle) stay clear of each other. The hammer's centre is handed over at y handover_y.
    grip_along = (0.03, 0.075)
    # When the head lies on robot0's side (-y), robot0 grips up to 6.5 cm out towards it, near the hammer's centre
    # of mass (~6 cm from the centre): the hammer pivots about the grip, and the further the grip from the centre
    # of mass, the more the hammer tilts, which lifts robot1's grip point up and in, out of its reach.
    grip_head0 = 0.065
    handover_y = -0.02

    def __init__(self, env, rng, bad):
        super().__init__(env, rng, bad)
        self.r1 = None
        self.head_along = None
        start_bin = env.sim.model.body_name2id(env.transport.objects["start_bin"].root_body)
        self.start_bin_y = float(env.sim.data.body_xpos[start_bin][1])
        self.ph = [0, 0]  # each arm's phase
        self.ph_steps = [0, 0]
        self.ph_entered = [None, None]
        self.handover_ready = False  # robot0 holds the hammer at the handover point
        self.taken = False  # robot1 has closed on the hammer
        self.released = False  # robot0 has let go
        self.finished = [False, False]
        self.lift_xy = [None, None]
        self.last_eef = [None, None]

    # -- geometry ------------------------------------------------------------------------------------------------

    def hammer(self, raw):
        """(centre, handle axis) of the payload: its body frame's z axis is the handle (the head is at +z)."""
        R = self.Rotation.from_quat(raw["payload_quat"]).as_matrix()
        return raw["payload_pos"], R[:, 2]

    def grip_point(self, raw, arm):
        """Robot `arm`'s point of the handle: grip_along[arm] from the centre towards its own side (robot0 -y)."""
        pos, axis = self.hammer(raw)
        s = (-1 if arm == 0 else 1) * (1 if axis[1] >= 0 else -1)
        return pos + s * self.along(raw, arm) * axis

    def along(self, raw, arm):
        """How far from the centre robot `arm` grips (grip_along, or robot0's grip next to the head)."""
        if arm == 1 or self.hammer(raw)[1][1] >= 0:
            return self.grip_along[arm]
        if self.head_along is None:  # fixed at the first call, while the hammer lies in the start bin
            pos, axis = self.hammer(raw)
            # The hand's footprint reaches 0.104 |sin| + 0.032 |cos| past the grip in y (the handle is within 30
            # degrees of y); keep it 2 cm inside the bin's -y wall.
            reach = 0.104 * abs(axis[0]) + 0.032 * abs(axis[1])
            room = (pos[1] - (self.start_bin_y - 0.145) - 0.02 - reach) / max(abs(axis[1]), 1e-6)
            self.head_along = float(np.clip(room, self.grip_along[0], self.grip_head0))
        return self.head_along

    def finger_yaw(self, raw, arm):
        hand = self.Rotation.from_quat(raw[f"robot{arm}_eef_quat"]).as_matrix()
        return float(np.arctan2(hand[1, 1], hand[0, 1]))  # the hand's y axis: the fingers close along it

    def turn_by(self, raw, arm, angle):
        now = self.Rotation.from_quat(raw[f"robot{arm}_eef_quat"])
        setattr(self, f"r{arm}", self.Rotation.from_euler("z", angle) * now)

    def across_handle(self, raw, arm):
        """The turn (mod pi) that sets arm's fingers across the hammer's handle."""
        _, axis = self.hammer(raw)
        handle_yaw = float(np.arctan2(axis[1], axis[0]))
        return _wrap(handle_yaw + np.pi / 2 - self.finger_yaw(raw, arm), np.pi)

    # -- the phase machinery, one per arm --------------------------------------------------------------------------

    def act(self, raw, success):
        self.count_success(success)
        out = []
        for arm, policy in ((0, self.policy0), (1, self.policy1)):
            if self.ph_entered[arm] != self.ph[arm]:
                self.ph_entered[arm], self.ph_steps[arm] = self.ph[arm], 0
                self.enter(raw, arm)
            out.append(policy(raw))
            self.ph_steps[arm] += 1
            self.last_eef[arm] = raw[f"robot{arm}_eef_pos"].copy()
        if all(self.finished):
            self.done = True
        return np.concatenate(out)

    def down_to(self, raw, arm, target):
        """A slow descent to `target` (at most 2 cm below the grip per step's goal): fast descents drag the grip
        sideways (robot1 by up to 4 cm), and a grasp closed while the arm still moves misses."""
        eef = raw[f"robot{arm}_eef_pos"]
        return np.array([target[0], target[1], max(target[2], eef[2] - 0.02)])

    def settled(self, raw, arm, target, tol):
        """At `target` and (nearly) still."""
        eef = raw[f"robot{arm}_eef_pos"]
        last = self.last_eef[arm]
        return self.near(raw, target, tol, arm) and last is not None and np.linalg.norm(eef - last) < 0.0015

    def step_to(self, arm, cond, limit):
        if cond or self.ph_steps[arm] > limit:
            self.ph[arm] += 1

    def enter(self, raw, arm):
        p = self.ph[arm]
        if (arm, p) in ((0, 3), (0, 10), (1, 3), (1, 7)):  # a lift goes straight up from where the grasp closed
            self.lift_xy[arm] = raw[f"robot{arm}_eef_pos"][:2].copy()
        if arm == 0 and p == 10:
            # Lift the hammer midway between the bin's -y and +y walls: an end within a centimetre of a wall drags
            # up along it and tilts the hammer in the grip (by ~40 degrees).
            pos, axis = self.hammer(raw)
            ends = [pos[1] + 0.135 * axis[1], pos[1] - 0.10 * axis[1]]  # the head's end, the handle's end
            lo_room = min(ends) - (self.start_bin_y - 0.14)
            hi_room = (self.start_bin_y + 0.14) - max(ends)
            self.lift_xy[0] = self.lift_xy[0] + [0.0, float(np.clip((hi_room - lo_room) / 2, -0.02, 0.02))]
        if arm == 0 and p == 7:  # fingers across the handle
            self.turn_by(raw, 0, self.across_handle(raw, 0))
        elif arm == 0 and p == 11:  # carrying: turn the handle along world y (the smaller way, head either side)
            _, axis = self.hammer(raw)
            self.turn_total = _wrap(np.pi / 2 - float(np.arctan2(axis[1], axis[0])), np.pi)
            self.turn_from = self.Rotation.from_quat(raw["robot0_eef_quat"])
        elif arm == 1 and p == 0:  # fingers square to the trash cube (mod 90 degrees)
            yaw = float(self.Rotation.from_quat(raw["trash_quat"]).as_euler("xyz")[2])
            self.turn_by(raw, 1, _wrap(yaw - self.finger_yaw(raw, 1), np.pi / 2))
        elif arm == 1 and p == 9:
            self.turn_by(raw, 1, self.across_handle(raw, 1))

    def policy0(self, raw):
        p, n, eef = self.ph[0], self.ph_steps[0], raw["robot0_eef_pos"]
        handle = raw["lid_handle_pos"]
        mv = lambda target, grip, gain=1.0: self.move(raw, target, grip, gain, arm=0)  # noqa: E731
        if p == 0:  # above the lid's handle
            target = handle + [0, 0, 0.08]
            self.step_to(0, self.near(raw, target, 0.01), 60)
            return mv(target, OPEN)
        if p == 1:  # down to it
            target = handle + [0, 0, 0.0]
            self.step_to(0, self.settled(raw, 0, target, 0.008), 50)
            return mv(self.down_to(raw, 0, target), OPEN)
        if p == 2:  # close
            self.step_to(0, n >= 12, 12)
            return mv(handle, CLOSED)
        # The lid goes off table 0's +x end (x 0.4) and drops to the floor. Setting it down on the table's -x half
        # instead swings the arm from side to side close above its base (0.36 m away, the elbow near its limit),
        # which twists the wrist to its joint limits, where it later stalls on the way to the handover.
        if p == 3:  # lift the lid clear of the bin (its rim is 4 cm below the lid then)
            target = np.array([*self.lift_xy[0], self.lid_z])
            self.step_to(0, abs(eef[2] - self.lid_z) < 0.015, 40)
            return mv(target, CLOSED)
        if p == 4:  # out past the table's end
            target = np.array([self.lid_x, self.lift_xy[0][1], self.lid_z])
            self.step_to(0, self.near(raw, target, 0.02), 60)
            return mv(target, CLOSED)
        if p in (5, 6):  # let go (phase 5 passes at once)
            self.step_to(0, p == 5 or n >= 8, 8)
            return mv(np.array([self.lid_x, self.lift_xy[0][1], self.lid_z]), OPEN)
        grip = self.grip_point(raw, 0) + self.offset + [0, 0, 0.002]
        if p == 7:  # above the hammer's -y side (clear of the bin's rim, 0.95), turning
            target = np.array([grip[0], grip[1], self.above_z])
            self.step_to(0, self.near(raw, target, 0.01) and n > 10, 80)
            return mv(target, OPEN)
        if p == 8:  # down to the handle
            target = grip + [0, 0, 0.0]
            self.step_to(0, self.settled(raw, 0, target, 0.006), 50)
            return mv(self.down_to(raw, 0, target), OPEN)
        if p == 9:  # close
            self.step_to(0, n >= 12, 12)
            return mv(grip, CLOSED)
        if p == 10:  # straight up, clear of the bin walls
            target = np.array([*self.lift_xy[0], self.carry_z])
            self.step_to(0, abs(eef[2] - self.carry_z) < 0.02, 40)
            return mv(target, CLOSED)
        gripper = OPEN if self.bad == "drop" and (p > 11 or n >= 2) else CLOSED
        meet = np.array([0.0, self.handover_y - self.along(raw, 0), self.carry_z])
        if p == 11:  # to the handover point, turning the handle along y (gradually: each step's error < pi)
            self.r0 = self.Rotation.from_euler("z", self.turn_total * min(1.0, n / 30)) * self.turn_from
            if (self.near(raw, meet, 0.015) and n > 35) or n > 100:
                if np.linalg.norm(self.hammer(raw)[0] - eef) > 0.12 or not self.near(raw, meet, 0.03):
                    # The hammer is not in the hand (missed, dropped), or the arm stalled short of the handover
                    # (its wrist at a joint limit): the attempt failed.
                    self.done = True
                self.handover_ready = True
                self.ph[0] += 1
            return mv(meet, gripper)
        if p == 12:  # hold until robot1 has closed
            self.step_to(0, self.taken, 200)
            return mv(meet, gripper)
        if p == 13:  # open
            if n >= 10:
                self.released = True
                self.ph[0] += 1
            return mv(meet, OPEN)
        if p == 14:  # up off the handle, then back towards the base
            up = self.carry_z + 0.06
            target = np.array([eef[0], eef[1], up]) if eef[2] < up - 0.02 else np.array([0.0, -0.30, up])
            if n > 40:
                self.finished[0] = True
            return mv(target, OPEN)
        return mv(eef, OPEN)

    def policy1(self, raw):
        p, n, eef = self.ph[1], self.ph_steps[1], raw["robot1_eef_pos"]
        trash, tbin = raw["trash_pos"], raw["trash_bin_pos"]
        mv = lambda target, grip, gain=1.0: self.move(raw, target, grip, gain, arm=1)  # noqa: E731
        if p == 0:  # above the trash (clear of the bin's rim), turning
            target = np.array([trash[0], trash[1], self.above_z])
            self.step_to(1, self.near(raw, target, 0.01, arm=1) and n > 10, 60)
            return mv(target, OPEN)
        if p == 1:  # down
            target = trash + [0, 0, 0.007]  # the finger bodies reach ~1.1 cm below the grip site
            self.step_to(1, self.settled(raw, 1, target, 0.006), 50)
            return mv(self.down_to(raw, 1, target), OPEN)
        if p == 2:  # close
            self.step_to(1, n >= 12, 12)
            return mv(trash + [0, 0, 0.007], CLOSED)
        if p == 3:  # up
            target = np.array([*self.lift_xy[1], self.carry_z])
            self.step_to(1, abs(eef[2] - self.carry_z) < 0.02, 40)
            return mv(target, CLOSED)
        if p == 4:  # across, above the trash bin
            target = np.array([tbin[0], tbin[1], self.carry_z])
            self.step_to(1, self.near(raw, target, 0.015, arm=1), 80)
            return mv(target, CLOSED)
        if p == 5:  # down into it
            target = np.array([tbin[0], tbin[1], 0.90])
            self.step_to(1, self.near(raw, target, 0.015, arm=1), 40)
            return mv(target, CLOSED)
        if p == 6:  # open
            self.step_to(1, n >= 8, 8)
            return mv(np.array([tbin[0], tbin[1], 0.90]), OPEN)
        wait = np.array([0.0, 0.25, self.carry_z + 0.05])
        if p == 7:  # up and over to wait beside the handover point
            target = np.array([*self.lift_xy[1], self.carry_z + 0.05]) if eef[2] < self.carry_z else wait
            self.step_to(1, self.near(raw, wait, 0.02, arm=1), 80)
            return mv(target, OPEN)
        if p == 8:  # wait for robot0
            self.step_to(1, self.handover_ready, 10**6)
            return mv(wait, OPEN)
        grip = self.grip_point(raw, 1) + [0, 0, 0.002]
        if p == 9:  # above the handle's +y side, turning
            target = grip + [0, 0, 0.08]
            self.step_to(1, self.near(raw, target, 0.01, arm=1) and n > 10, 60)
            return mv(target, OPEN)
        if p == 10:  # down to the handle
            target = grip + [0, 0, 0.0]
            self.step_to(1, self.settled(raw, 1, target, 0.006), 50)
            return mv(self.down_to(raw, 1, target), OPEN)
        if p == 11:  # close
            if n >= 12:
                self.taken = True
                self.ph[1] += 1
            return mv(grip, CLOSED)
        if p == 12:  # hold until robot0 has let go
            self.step_to(1, self.released, 100)
            return mv(eef, CLOSED)
        pos, _ = self.hammer(raw)
        goal = raw["target_bin_pos"]
        to_goal = goal[:2] - pos[:2]  # move the grip so that the hammer's centre goes over the bin
        if p == 13 and n == 0 and np.linalg.norm(pos - eef) > 0.12:
            self.done = True  # robot1 does not hold the hammer: the attempt failed
        if p == 13:  # back towards the base first (far out, the arm stalls), then the hammer's centre over the bin
            target = np.array([eef[0] + to_goal[0], eef[1] + to_goal[1], self.carry_z])
            if eef[1] < 0.25:
                target[0] = eef[0]
            self.step_to(1, np.linalg.norm(to_goal) < 0.015 or n > 100, 100)
            return mv(target, CLOSED)
        if p == 14:  # down until the hammer is low in the bin
            target = np.array([eef[0] + to_goal[0], eef[1] + to_goal[1], eef[2] - (pos[2] - 0.84)])
            self.step_to(1, pos[2] < 0.85, 50)
            return mv(target, CLOSED)
        if p == 15:  # open
            self.step_to(1, n >= 10, 10)
            return mv(eef, OPEN)
        if p == 16:  # back up
            if n > 30:
                self.finished[1] = True
            return mv(np.array([eef[0], eef[1], self.carry_z]), OPEN)
        return mv(eef, OPEN)


SCRIPTS = {"lift": LiftScript, "can": CanScript, "square": SquareScript, "transport": TransportScript}
BAD_MODES = ("offset", "drop")


# ---- recording --------------------------------------------------------------------------------------------------

_slots = {}


def _slot(task):
    # One env per task in this process, reseeded per episode like the simulator's slots.
    if task not in _slots:
        _slots[task] = rs.Slot(task)
    return _slots[task]


def _extra(raw, n_robots):
    return {f"robot{r}_{k}": np.asarray(raw[f"robot{r}_{k}"], dtype=np.float64)
            for r in range(n_robots) for k in EXTRA_ROBOT_KEYS}


def _obs_dict(slot, raw):
    """robomimic's obs keys for this step: DPPO's low-dim keys (the simulator's vector, split) and extras."""
    vec = slot.observe(raw)
    out, i = {}, 0
    for key, d in zip(slot.keys, rs.describe(slot.task)["key_dims"]):
        out[key] = vec[i:i + d]
        i += d
    out.update(_extra(raw, len(rs.TASKS[slot.task]["robots"])))
    return out


def record_demo(task, seed, episode, p_bad=0.0, sigma=0.0):
    """One scripted episode. Returns {"obs": {key: [T, d]}, "next_obs": {...}, "states": [T, S],
    "actions": [T, A], "rewards": [T], "dones": [T], "success": bool, "bad": None | "offset" | "drop",
    "seed", "episode"}; "success" is DPPO's (some run of act_steps consecutive rewarded steps)."""
    if task not in SCRIPTS:
        raise ValueError(f"no scripted demonstrator for task {task!r}; have: {sorted(SCRIPTS)}")
    if not (0.0 <= p_bad <= 1.0) or sigma < 0:
        raise ValueError(f"dial out of range: p_bad {p_bad!r} must be in [0, 1], sigma {sigma!r} >= 0")
    slot = _slot(task)
    slot.reset(seed, episode)
    # The dial's draws come from their own stream of (seed, episode), never from the env's generator.
    rng = np.random.default_rng(np.random.SeedSequence([seed, episode, 0xD1A1]))
    bad = BAD_MODES[int(rng.integers(len(BAD_MODES)))] if rng.random() < p_bad else None
    script = SCRIPTS[task](slot.env, rng, bad)
    act_steps = rs.TASKS[task]["act_steps"]
    obs, next_obs, states, actions, rewards, dones = [], [], [], [], [], []
    run = best_run = 0
    reward = 0.0
    current = _obs_dict(slot, slot.raw)
    while not script.done and slot.steps < slot.max_steps:
        raw = slot.raw
        obs.append(current)
        states.append(slot.env.sim.get_state().flatten())
        a = script.act(raw, reward >= 1.0)
        if sigma > 0:
            for r in range(len(a) // 7):  # each arm's six numbers, robot0's first (the one-arm draw unchanged)
                a[7 * r:7 * r + 6] += sigma * rng.standard_normal(6)
        a = np.clip(a, -1.0, 1.0)
        reward = slot.step_one(a)
        actions.append(a)
        rewards.append(reward)
        dones.append(int(reward >= 1.0))
        current = _obs_dict(slot, slot.raw)
        next_obs.append(current)
        run = run + 1 if reward >= 1.0 else 0
        best_run = max(best_run, run)
    dones[-1] = 1
    stack = lambda ds: {k: np.stack([d[k] for d in ds]) for k in ds[0]}  # noqa: E731
    return {
        "obs": stack(obs),
        "next_obs": stack(next_obs),
        "states": np.stack(states),
        "actions": np.stack(actions),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "dones": np.asarray(dones, dtype=np.int64),
        "success": best_run >= act_steps,
        "bad": bad,
        "seed": seed,
        "episode": episode,
    }


def record_demos(task, seed, n, p_bad=0.0, sigma=0.0, first_episode=0):
    """n demonstrations, episodes first_episode .. first_episode + n - 1 of `seed`."""
    return [record_demo(task, seed, first_episode + i, p_bad, sigma) for i in range(n)]


def demo_arrays(task, demos):
    """The demonstrations as DPPO's raw arrays: {states [N, obs_dim] (low-dim keys concatenated in DPPO's order),
    actions [N, A], rewards [N], terminals [N] bool (all False, as DPPO writes), traj_lengths [n] int64}."""
    keys = rs.TASKS[task]["low_dim_keys"]
    return {
        "states": np.concatenate([np.hstack([d["obs"][k] for k in keys]) for d in demos]),
        "actions": np.concatenate([d["actions"] for d in demos]),
        "rewards": np.concatenate([d["rewards"] for d in demos]),
        "terminals": np.zeros(sum(len(d["actions"]) for d in demos), dtype=bool),
        "traj_lengths": np.array([len(d["actions"]) for d in demos], dtype=np.int64),
    }


# ---- DPPO layout ------------------------------------------------------------------------------------------------

def dppo_normalization(states, actions):
    # DPPO starts the running min/max at zeros, so every range includes 0.
    return {
        "obs_min": np.minimum(0.0, states.min(axis=0)),
        "obs_max": np.maximum(0.0, states.max(axis=0)),
        "action_min": np.minimum(0.0, actions.min(axis=0)),
        "action_max": np.maximum(0.0, actions.max(axis=0)),
    }


def _savez_atomic(path, **arrays):
    """np.savez_compressed into a temporary file beside `path`, then one rename: a reader never sees half a file.
    (Through a file object, because savez appends ".npz" to a temporary name that lacks it.)"""
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def _scale(x, lo, hi):
    return 2 * (x - lo) / (hi - lo + 1e-6) - 1


def write_dppo(out_dir, arrays, normalize=True):
    """train.npz (+ normalization.npz when normalize, DPPO's --normalize) from demo_arrays-style raw arrays."""
    os.makedirs(out_dir, exist_ok=True)
    states, actions = arrays["states"], arrays["actions"]
    if normalize:
        norm = dppo_normalization(states, actions)
        _savez_atomic(os.path.join(out_dir, "normalization.npz"), **norm)
        states = _scale(states, norm["obs_min"], norm["obs_max"])
        actions = _scale(actions, norm["action_min"], norm["action_max"])
    _savez_atomic(
        os.path.join(out_dir, "train.npz"),
        states=states,
        actions=actions,
        rewards=arrays["rewards"],
        terminals=np.zeros(len(states), dtype=bool),
        traj_lengths=np.asarray(arrays["traj_lengths"]),
    )


# ---- robomimic layout -------------------------------------------------------------------------------------------

def write_robomimic_hdf5(path, task, demos, model_xml=True):
    import h5py

    env = _slot(task).env
    xml = env.sim.model.get_xml() if model_xml else None
    tmp = path + ".tmp"
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for i, d in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=d["actions"])
            g.create_dataset("rewards", data=d["rewards"])
            g.create_dataset("dones", data=d["dones"])
            g.create_dataset("states", data=d["states"])
            for k, v in d["obs"].items():
                g.create_dataset(f"obs/{k}", data=v)
            for k, v in d["next_obs"].items():
                g.create_dataset(f"next_obs/{k}", data=v)
            g.attrs["num_samples"] = len(d["actions"])
            if xml is not None:
                g.attrs["model_file"] = xml
            total += len(d["actions"])
        data.attrs["total"] = total
        data.attrs["env_args"] = rs.env_args_json(task)
    os.replace(tmp, path)


def hdf5_to_dppo(path, out_dir, normalize=True):
    """DPPO's process_robomimic_dataset.py (val_split 0): robomimic HDF5 -> train.npz + normalization.npz."""
    arrays = rs.read_robomimic_hdf5(path)
    write_dppo(out_dir, arrays, normalize=normalize)
    return arrays


# ---- the output directory ---------------------------------------------------------------------------------------

OUTPUTS = ("train.npz", "normalization.npz", "low_dim.hdf5")
# Written into every directory this script records into, before any data file: what it finds there next time is
# then either robofft's own (replaced) or someone else's (refused).
MARKER = "robofft_demos.json"


def _write_marker(out_dir, record):
    tmp = os.path.join(out_dir, MARKER + ".tmp")
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, os.path.join(out_dir, MARKER))


def claim_out_dir(out_dir, dial):
    """Makes `out_dir` robofft's before anything is recorded, or raises ValueError naming the path: a symlink (the
    directory or any file this script would write) is never written through, and a dataset file robofft did not
    record — DPPO's train.npz or a robomimic HDF5 a user put there, with no marker beside it — is never replaced."""
    if os.path.islink(out_dir):
        raise ValueError(f"{out_dir} is a symlink: demonstrations are written only into a real directory")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"{out_dir} exists and is not a directory")
    marker = os.path.join(out_dir, MARKER)
    ours = os.path.isfile(marker) and not os.path.islink(marker)
    for name in OUTPUTS + (MARKER,):
        path = os.path.join(out_dir, name)
        if os.path.islink(path):
            raise ValueError(f"{path} is a symlink: robofft does not write through it")
        if os.path.lexists(path) and not ours:
            raise ValueError(
                f"{path} exists and robofft did not record it (no {MARKER} beside it), so it is left as it is: "
                f"record into another directory, or clone that dataset directly with "
                f"`robofft pretrain --robomimic {dial['task']} --dataset {out_dir}`"
            )
    os.makedirs(out_dir, exist_ok=True)
    _write_marker(out_dir, {**dial, "summary": None})


def summary(demos):
    lengths = [len(d["actions"]) for d in demos]
    return {
        "n": len(demos),
        "success_rate": float(np.mean([d["success"] for d in demos])),
        "bad": int(sum(d["bad"] is not None for d in demos)),
        "mean_length": float(np.mean(lengths)),
        "transitions": int(sum(lengths)),
    }


def main(argv):
    import argparse

    p = argparse.ArgumentParser(description="Record scripted Robomimic demonstrations in both layouts.")
    p.add_argument("task", choices=sorted(SCRIPTS))
    p.add_argument("n", type=int)
    p.add_argument("out_dir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--p-bad", type=float, default=0.0)
    p.add_argument("--sigma", type=float, default=0.0)
    a = p.parse_args(argv)
    dial = {"task": a.task, "n": a.n, "seed": a.seed, "p_bad": a.p_bad, "sigma": a.sigma}
    try:
        claim_out_dir(a.out_dir, dial)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    demos = record_demos(a.task, a.seed, a.n, a.p_bad, a.sigma)
    write_dppo(a.out_dir, demo_arrays(a.task, demos))
    write_robomimic_hdf5(os.path.join(a.out_dir, "low_dim.hdf5"), a.task, demos)
    _write_marker(a.out_dir, {**dial, "summary": summary(demos)})
    print(json.dumps(summary(demos)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
