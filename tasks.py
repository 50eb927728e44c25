"""The task suite (paper Sec. 5): each Task's bodies, randomisation, hidden variables, success
test and expert; TASKS, the registry by name; make(name), its TactileEnv; collect(), the
experts' demonstrations. Importing this file registers every task with Gymnasium as
TactileWAM/<name>-v0. Tasks build their scenes with envs' helpers and act through a TactileEnv;
envs.py never imports this file.

Experts are scripts (Python generators, one action per control step) that move the arm's
commanded targets, never its measured joints: joints deflect under loads, and an expert that
corrected those deflections would write the hidden load into its actions. Each expert reads a
hidden variable only from the step at which the touch observation determines it, and says so
where it reads it. The tactile-blind expert (blind=True) runs the same script with the nominal
value instead, so its actions never depend on the hidden answer.

Tasks (env.hidden() gives what only touch reveals; -> what the tactile-blind expert assumes)
  peg     grasped square peg, 1.5 mm clearance; in-hand offset and tilt -> centred, aligned.
  usb     flat plug, 0.8 mm clearance, socket turned up to 0.5 rad; in-hand offset and tilt.
  power   two-prong plug, socket turned up to 90 deg either way round (marked, visible);
          in-hand offset and tilt. The three succeed with the plug seated: deep, centred
          and upright (InsertTask.success).
  lift    fragile box of unknown mass: slips if gripped too weakly, fails above 1.6x the
          grip its weight needs -> the grip for the heaviest box.
  sort    look-alike boxes, plain or with fine ribs that run one of three ways, one bin each
          -> ribs across.
  search  a table-coloured box in the dark, anywhere along a 5 cm line, to be put in a tight
          tray -> the line's centre.
  pick    control task (needs_touch False): a box in plain view, picked up.
"""
import functools
import glob
import os

import gymnasium
import numpy as np

from envs import (ACTION_DIM, CONTACT_N, CONTROL_HZ, FINGER_KP, GEL_SOLIMP, MAX_STEP_M,
                  MAX_TURN_RAD, MODEL_ACTION_DIM, OBJ_ARMATURE, PAD_HALF_M, TAXELS, TactileEnv,
                  box_xml, expert_policy, opening_to_grip, socket_xml)

EXPERT_GAIN = 0.6  # fraction of the error corrected per step; 1.0 overshoots the actuator lag
MOVE_GAIN = 1.0  # the same for moves of the commanded target alone (no lag in the loop)
GRAVITY_MPS2 = 9.81
OBJ_CONTACT = {"priority": "1", "solimp": GEL_SOLIMP}  # see PickTask.objects_xml
# A seated plug (InsertTask.success) is coaxial with its socket. Depth alone also passes a plug
# dropped into the socket, leaning 7-18 deg on the rim; the expert's stay within 1 deg (2.7
# under demo noise).
SEAT_TILT_RAD = np.radians(4.0)
WALL_GIVE_M = 0.0015  # a pushed plug sinks up to 1.1 mm into the socket's soft walls (demos)


def _quat_y(angle):
    return np.array([np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0])


def _quat_z(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _commanded(env):
    """Commanded TCP position and hand rotation (slides, then yaw, then pitch)."""
    x, y, z, pitch, yaw = env.target
    return np.array([x, y, z]), _rot_z(yaw) @ _rot_y(pitch)


def _clip_action(a):
    return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _gate(err, tol, width):
    """1 below tol, 0 above tol + width, linear between: smooth 'close enough'."""
    return float(np.clip(1 - (err - tol) / width, 0, 1))


class Task:
    """A task: its bodies, randomisation, hidden variables, success test and expert."""
    name = ""
    instruction = ""
    max_steps = 50
    action_dims = (0, 1, 2, 6)  # indices into [dx, dy, dz, droll, dpitch, dyaw, grip, pad]
    always_dim = False
    needs_touch = True  # False: a control task that the camera alone can solve
    hidden_keys = ()  # entries of the sampled episode that the expert's labels depend on
    held_body = ""  # the body the hand holds or goes for

    def hidden(self, state):
        """{name: float, or int for a category} of the episode's hidden variables."""
        return {k: state[k] if isinstance(state[k], (int, np.integer)) else float(state[k])
                for k in self.hidden_keys}

    def objects_xml(self):
        raise NotImplementedError

    def texture(self, env, depth):
        """The gel's depth map (2, T, T) m with any surface texture the contact solver does not
        resolve (env.taxel_positions() places the taxels). Plain by default."""
        return depth

    def sample(self, rng):
        """Draw the episode's hidden and visible parameters (a dict)."""
        raise NotImplementedError

    def place(self, env, state):
        raise NotImplementedError

    def success(self, env):
        raise NotImplementedError

    def script(self, env, blind):
        """A generator of actions, one per control step."""
        raise NotImplementedError

    def expert(self, env, blind):
        steps = self.script(env, blind)
        return lambda obs: next(steps)


# ----------------------------------------------------------------------------- insertion
class InsertTask(Task):
    """Insert a grasped plug into a socket. The plug starts grasped with a random in-hand offset
    along the pads and tilt about the pad normal: the imprint's place and angle on the pads.
    The finger guard hides the plug from the wrist camera, and in the front camera it is a
    pixel or two behind the near finger. The socket moves and turns (visible); a polarised
    socket is marked on its wide slot's side (visible)."""
    socket_depth_m = 0.025
    insert_depth_m = 0.01  # success: the tip this far below the top (the pads stop it at 14 mm)
    socket_range_m = 0.03
    hover_m = 0.012  # the tip waits this far above the socket until it is aligned
    hidden_keys = ("offset", "tilt")
    held_body = "plug"

    def __init__(self, name, instruction, plug, tip_z, slots, clearance_m, offset_max_m=0.008,
                 tilt_max_rad=0.1, yaw_max_rad=0.0, polarised=False, max_steps=40):
        self.name, self.instruction, self.max_steps = name, instruction, max_steps
        self.plug = plug  # [(name, pos, half size)] boxes in the plug frame (its grasped part)
        self.tip_z = tip_z  # the plug's lowest point on its axis, in its frame
        self.clearance_m = clearance_m  # per side, between the plug and its slot
        self.slots = [(cx, hx + clearance_m, hy + clearance_m) for cx, hx, hy in slots]
        self.offset_max_m, self.tilt_max_rad = offset_max_m, tilt_max_rad
        self.yaw_max_rad, self.polarised = yaw_max_rad, polarised
        self.grasp_half_m = plug[0][2][1]  # the first box is held between the pads
        self.action_dims = (0, 1, 2, 4, 5, 6) if yaw_max_rad or polarised else (0, 1, 2, 4, 6)

    def objects_xml(self):
        boxes = "".join(box_xml(n, p, h, "0.9 0.5 0.1 1", mass="0.02") for n, p, h in self.plug)
        mark = box_xml("socket_mark", (0.03, 0, self.socket_depth_m), (0.006, 0.03, 0.0008),
                       "0.95 0.95 0.95 1") if self.polarised else ""
        return (socket_xml("socket", self.slots, self.socket_depth_m, extra=mark) +
                f'<body name="plug"><freejoint name="plug"/>{boxes}</body>')

    def sample(self, rng):
        r = self.socket_range_m
        return {"socket": rng.uniform(-r, r, 2),
                "socket_yaw": rng.uniform(-self.yaw_max_rad, self.yaw_max_rad),
                "flip": int(rng.integers(2)) if self.polarised else 0,  # marked: visible
                "start": rng.uniform(-0.015, 0.015, 2),
                "offset": rng.uniform(-self.offset_max_m, self.offset_max_m),
                "tilt": rng.uniform(-self.tilt_max_rad, self.tilt_max_rad),
                "grip0": 1.0}

    def place(self, env, s):
        env.model.body("socket").pos[:] = [*s["socket"], 0.0]
        env.model.body("socket").quat[:] = _quat_z(s["socket_yaw"] + np.pi * s["flip"])
        tcp = np.array([*s["start"], self.socket_depth_m + 0.035 - self.tip_z])
        env.set_gripper(tcp, opening=self.grasp_half_m - 0.0003)
        env.set_free("plug", tcp + [s["offset"], 0, 0], _quat_y(s["tilt"]))

    def tip(self, env):
        b = env.data.body("plug")
        return b.xpos + b.xmat.reshape(3, 3) @ [0, 0, self.tip_z]

    def success(self, env):
        """Seated: the tip insert_depth_m below the socket's top, the plug's axis within the
        clearance (plus WALL_GIVE_M) of the socket's at the tip, in the socket's frame, and
        at most SEAT_TILT_RAD from it."""
        tip, socket = self.tip(env), env.data.body("socket")
        offset = (tip - socket.xpos) @ socket.xmat.reshape(3, 3)  # socket frame
        tilt = np.arccos(np.clip(env.data.body("plug").xmat[8], -1, 1))  # the socket's axis is z
        centred = np.all(np.abs(offset[:2]) <= self.clearance_m + WALL_GIVE_M)
        deep = tip[2] < self.socket_depth_m - self.insert_depth_m
        return bool(centred and tilt <= SEAT_TILT_RAD and deep)

    def script(self, env, blind):
        s = env.state
        yaw_goal = s["socket_yaw"] + np.pi * s["flip"]
        socket = env.data.body("socket").xpos[:2].copy()
        while True:
            tcp, hand = _commanded(env)
            if blind:  # nominal grasp: the plug centred on the pads and aligned with the hand
                tip, axis = tcp + hand @ [0, 0, self.tip_z], hand[:, 2]
            else:  # read from step 0: the imprint shows the plug's place and angle on the pads
                tip, axis = self.tip(env), env.data.body("plug").xmat.reshape(3, 3)[:, 2]
            local = _rot_z(env.target[4]).T @ axis
            tilt = np.arctan2(local[0], local[2])  # plug axis from vertical, about hand y
            yaw_err = _wrap(yaw_goal - env.target[4])
            err = socket - tip[:2]
            # Smooth gate: hover above the socket until aligned, then go down (no mode switch).
            aligned = (_gate(np.linalg.norm(err), 0.0005, 0.002) * _gate(abs(tilt), 0.01, 0.03)
                       * _gate(abs(yaw_err), 0.01, 0.03))
            z_goal = self.socket_depth_m + self.hover_m - aligned * (self.hover_m + 0.02)
            move = EXPERT_GAIN * np.array([err[0], err[1], z_goal - tip[2]]) / MAX_STEP_M
            yield _clip_action([*move, 0, -EXPERT_GAIN * tilt / MAX_TURN_RAD,
                                EXPERT_GAIN * yaw_err / MAX_TURN_RAD, 1])


# ----------------------------------------------------------------------------- pick and place
class PickTask(Task):
    """A box on the table grasped from above; pick, lift, sort and search differ in what is
    hidden. The script: approach, descend, close, lift, and (sort, search) carry, lower,
    release."""
    obj_half = (0.012, 0.015, 0.03)  # narrower than a pad, so the imprint has edges
    obj_rgba = "0.8 0.75 0.2 1"
    held_body = "obj"
    lift_z_m = 0.1  # TCP height of the lift
    place_z_m = 0.065  # TCP height when releasing over a bin
    hover_m = 0.05  # approach height of the TCP above the grasp height
    grip_n = 2.0  # normal force per pad of the expert's grasp
    mu = 0.6  # the box's friction on the pads (a catalogue value, known)
    tol_m = 0.003  # a commanded move is done this close to its goal
    lift_accel_m = 0.001  # the lift's rise per step grows by this much each step
    lift_speed_m = 0.005  # and is at most this much
    near_m = 0.005  # gap between each pad and the box before the squeeze
    squeeze_steps = 4
    armature_kgm2 = OBJ_ARMATURE

    def objects_xml(self):
        # priority: the object's friction rules its contacts, so it carries the gel's softness
        geom = box_xml("obj", (0, 0, 0), self.obj_half, self.obj_rgba, mass="0.1",
                       friction=f"{self.mu} 0.01 0.001", **OBJ_CONTACT)
        joint = f'<joint name="obj" type="free" armature="{self.armature_kgm2}"/>'
        return f'<body name="obj">{joint}{geom}</body>'

    def place(self, env, s):
        env.set_gripper([*s["start"], self.lift_z_m])
        env.set_free("obj", [*s["obj"], self.obj_half[2]])

    def set_mass(self, env, mass):
        """Give the box a mass (a solid box's inertia); it looks the same at every mass."""
        b, (hx, hy, hz) = env.model.body("obj"), self.obj_half
        b.mass[0] = mass
        b.inertia[:] = mass / 3 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])

    def grip_for(self, force_n):
        """Grip command whose position target squeezes the object with force_n per pad."""
        return opening_to_grip(self.obj_half[1] - force_n / FINGER_KP)

    def held(self, env):
        """Lifted: the hand up, the box clear of the table and still between both pads."""
        tcp, obj = env.tcp(), env.data.body("obj").xpos
        return bool(tcp[2] > self.lift_z_m - 0.015 and obj[2] - self.obj_half[2] > 0.02
                    and env.normal_force.min() > CONTACT_N)

    def success(self, env):
        return self.held(env)

    @staticmethod
    def move(env, goal, grip, steps=1):
        """Actions that bring the commanded TCP towards goal (xyz) with a grip command, until
        it is within tol_m (and for at least `steps` steps)."""
        while True:
            err = np.asarray(goal) - env.target[:3]
            yield _clip_action([*(MOVE_GAIN * err / MAX_STEP_M), 0, 0, 0, grip])
            steps -= 1
            if steps <= 0 and np.linalg.norm(err) < PickTask.tol_m:
                return

    def grasp(self, env, xy, force_n, blind):
        """Approach and descend with the pads open, close to a few mm from the box, then
        squeeze gradually (closing at full speed would hit it); returns the grip command."""
        z = self.obj_half[2]
        yield from self.move(env, [*xy, z + self.hover_m], -1.0)
        yield from self.move(env, [*xy, z], -1.0)
        near = opening_to_grip(self.obj_half[1] + self.near_m)
        yield from self.move(env, [*xy, z], near, steps=4)  # the fingers take 0.3 s
        grip = self.grip_for(force_n)
        for g in np.linspace(near, grip, self.squeeze_steps + 1)[1:]:
            yield from self.move(env, [*xy, z], g)
        yield from self.move(env, [*xy, z], grip)
        return grip

    def lift(self, env, xy, grip):
        """Rise to lift_z_m, speeding up by LIFT_ACCEL_M per step: a jerk would shake a gentle
        grip loose."""
        k = 1
        while env.target[2] < self.lift_z_m - self.tol_m:
            rise = min(k * self.lift_accel_m, self.lift_speed_m, self.lift_z_m - env.target[2])
            err = np.array([*xy, env.target[2] + rise]) - env.target[:3]
            yield _clip_action([*(err / MAX_STEP_M), 0, 0, 0, grip])
            k += 1

    def script(self, env, blind):
        xy = env.data.body("obj").xpos[:2].copy()  # visible to the camera
        grip = yield from self.grasp(env, xy, self.grip_n, blind)
        yield from self.lift(env, xy, grip)
        yield from self.finish(env, grip, blind)

    def finish(self, env, grip, blind):
        """After the lift: hold still (pick, lift)."""
        while True:
            yield from self.move(env, env.target[:3].copy(), grip)

    def carry(self, env, place_xy, grip):
        """Carry the lifted object over place_xy, lower it and let go (opening the pads only
        a little, so that they stay clear of a bin's walls)."""
        yield from self.move(env, [*place_xy, self.lift_z_m], grip)
        yield from self.move(env, [*place_xy, self.place_z_m], grip)
        while True:
            yield from self.move(env, [*place_xy, self.place_z_m],
                                 opening_to_grip(self.obj_half[1] + self.near_m))


class PickControlTask(PickTask):
    """Control task: a box in plain view anywhere in an 8 cm square; the camera suffices, so
    the tactile-blind expert is the expert."""
    name = "pick"
    instruction = "pick up the box"
    max_steps = 45  # the expert takes about 33
    needs_touch = False
    region_m = 0.04

    def sample(self, rng):
        return {"obj": rng.uniform(-self.region_m, self.region_m, 2),
                "start": rng.uniform(-0.02, 0.02, 2)}

    def hidden(self, state):
        return {"obj_x": float(state["obj"][0]), "obj_y": float(state["obj"][1])}


class LiftTask(PickTask):
    """Lift a fragile box of unknown mass gently: a grip weaker than its weight needs lets it
    slip, one more than GENTLE times that force fails. The box looks the same at every mass;
    the markers show the load it puts on the gel."""
    name = "lift"
    instruction = "lift the object gently, without letting it slip"
    max_steps = 60  # the expert takes up to 44; a policy needs slack (test)
    mass_kg = (0.03, 0.3)
    gentle = 1.6  # success: peak pad force <= gentle * minimum holding force + GENTLE_SLACK_N
    gentle_slack_n = 0.15
    light_n = 0.3  # first grip: holds only the lightest boxes
    tighten = 1.3  # grip growth per step while the box slips
    trim = 1.1  # grip growth per step while the grip holds with less than MARGIN to spare
    margin = 1.3  # the grip over the force that the measured load needs (soft friction creeps
    # near its limit)
    feel_m = 0.0005  # the TCP rises this much per step while the grip is tuned
    armature_kgm2 = 4 * OBJ_ARMATURE  # the lightest boxes blew up under random pushes at 1x
    hidden_keys = ("mass",)

    def sample(self, rng):
        return {"obj": rng.uniform(-0.02, 0.02, 2), "start": rng.uniform(-0.02, 0.02, 2),
                "mass": rng.uniform(*self.mass_kg)}

    def place(self, env, s):
        self.set_mass(env, s["mass"])
        super().place(env, s)

    def need_n(self, mass):
        """Normal force per pad at which the friction of two pads carries the weight."""
        return mass * GRAVITY_MPS2 / (2 * self.mu)

    def grasp(self, env, xy, force_n, blind):
        if blind:  # the grip that holds the heaviest catalogue box, whatever this one weighs
            return (yield from super().grasp(env, xy, 1.6 * self.need_n(self.mass_kg[1]), blind))
        force = self.light_n
        yield from super().grasp(env, xy, force, blind)
        calm = 0
        while calm < 2:  # rise slowly until two steps in a row show a secure grip
            yield _clip_action([0, 0, self.feel_m / MAX_STEP_M, 0, 0, 0, self.grip_for(force)])
            # Read each step from the markers whether the box slides over the gel (left behind
            # by the rise), and the load it puts on the gel; the imprint gives the grip force.
            slipping = env.slip.max() > 0.5 * self.feel_m * CONTROL_HZ
            load = np.abs(env.shear_force[:, 1]).mean()
            short = env.normal_force.mean() < self.margin * load / self.mu
            calm = 0 if slipping or short else calm + 1
            force *= self.tighten if slipping else self.trim if short else 1.0
        return self.grip_for(force)

    def success(self, env):
        limit = self.gentle * self.need_n(env.state["mass"]) + self.gentle_slack_n
        return self.held(env) and env.peak_force <= limit


class SortTask(PickTask):
    """Look-alike boxes whose held faces are plain or carry a fine rib texture that runs one of
    three ways, one bin each (plain: yellow at -y; vertical: red at -x; horizontal: green at
    +y; diagonal: blue at +x). Ribs this fine (RIB_M tall) change neither how the box sits in
    the grasp nor a camera pixel, and are below what the contact solver resolves, so the
    sensor model adds them to the gel's depth map where the pad touches a face (`texture`):
    every class has the same mechanics and look, and only the imprint shows the stripes.
    Grasp, lift, read the stripes' direction, place."""
    name = "sort"
    instruction = ("put the object in the yellow bin if it is plain, the red bin if its ribs run "
                   "up, the green bin if they run across, the blue bin if they run diagonally")
    max_steps = 80  # the expert takes up to 58
    grip_n = 4.0
    place_z_m = 0.037  # set down on the bin's floor
    bin_m = 0.12  # the open fingers clear the bins' walls wherever the box lies
    rib_m = 0.0005  # a quarter of DEPTH_REF_M: plain in the image
    rib_pitch_m = 0.006
    classes = {"plain": ((0, -bin_m), "0.8 0.7 0.2 1"),
               "vertical": ((-bin_m, 0), "0.8 0.2 0.2 1"),
               "horizontal": ((0, bin_m), "0.2 0.7 0.2 1"),
               "diagonal": ((bin_m, 0), "0.2 0.3 0.8 1")}  # (bin centre, bin colour)
    hidden_keys = ("kind",)

    def objects_xml(self):
        bins = "".join(self._bin_xml(n, xy, rgba) for n, (xy, rgba) in self.classes.items())
        return super().objects_xml() + bins

    def texture(self, env, depth):
        """The ribs' extra depth where a pad presses a held face: a square wave along the face
        in the box's own frame, so the stripes move with the box in the grasp."""
        kind = list(self.classes)[env.state["kind"]]
        if kind == "plain":
            return depth
        obj = env.data.body("obj")
        local = (env.taxel_positions() - obj.xpos) @ obj.xmat.reshape(3, 3)  # box frame
        x, z = local[..., 0], local[..., 2]
        along = {"vertical": x, "horizontal": z, "diagonal": (x + z) / np.sqrt(2)}[kind]
        ribs = np.cos(2 * np.pi * along / self.rib_pitch_m) > 0
        hx, hy, hz = self.obj_half
        on_face = ((np.abs(np.abs(local[..., 1]) - hy) < 0.004) & (np.abs(x) < hx)
                   & (np.abs(z) < hz) & (depth > 0))  # pressed into a held face
        return depth + self.rib_m * (ribs & on_face)

    @staticmethod
    def _bin_xml(name, xy, rgba, half=0.04, wall=0.004, height=0.015):
        geoms = [box_xml(f"bin_{name}_floor", (0, 0, 0.002), (half, half, 0.002), rgba)]
        for i, (px, py, sx, sy) in enumerate(((half, 0, wall, half), (-half, 0, wall, half),
                                              (0, half, half, wall), (0, -half, half, wall))):
            geoms.append(box_xml(f"bin_{name}_{i}", (px, py, height), (sx, sy, height), rgba))
        return f'<body name="bin_{name}" pos="{xy[0]} {xy[1]} 0">{"".join(geoms)}</body>'

    def sample(self, rng):
        return {"obj": rng.uniform(-0.01, 0.01, 2), "start": rng.uniform(-0.02, 0.02, 2),
                "kind": int(rng.integers(len(self.classes)))}

    @staticmethod
    def feel_ribs(env):
        """The ribs' direction from the left pad's imprint: the rib edges are depth steps
        inside the imprint; stripes that run up (rows alike) step across columns only, those
        across step across rows only, diagonal ones both ways."""
        d, step = env.depth_maps()[0], SortTask.rib_m / 2
        inside = d > 0
        for _ in range(3):  # away from the imprint's rim, where the gel's depth falls steeply
            inside[1:-1, 1:-1] &= (inside[:-2, 1:-1] & inside[2:, 1:-1] & inside[1:-1, :-2]
                                   & inside[1:-1, 2:])
            inside[[0, -1]] = inside[:, [0, -1]] = False
        cols = (np.abs(np.diff(d, axis=1)) > step) & inside[:, 1:] & inside[:, :-1]
        rows = (np.abs(np.diff(d, axis=0)) > step) & inside[1:] & inside[:-1]
        if cols.sum() + rows.sum() < 10:  # a rib edge is a line of steps, about 20 long
            return "plain"
        share = rows.sum() / (cols.sum() + rows.sum())  # 0: vertical, 1: horizontal
        return "vertical" if share < 0.25 else "horizontal" if share > 0.75 else "diagonal"

    def finish(self, env, grip, blind):
        kind = "horizontal" if blind else self.feel_ribs(env)  # read once grasped: the imprint
        yield from self.carry(env, np.array(self.classes[kind][0], dtype=float), grip)

    def success(self, env):
        obj = env.data.body("obj").xpos
        goal = np.array(list(self.classes.values())[env.state["kind"]][0])
        return bool(np.all(np.abs(obj[:2] - goal) < 0.035) and obj[2] < 0.04
                    and env.normal_force.max() < CONTACT_N)


class SearchTask(PickTask):
    """Find a box in the dark and put it in a tight tray: the box, coloured like the table,
    lies somewhere along a 5 cm line, in dim light with a noisy camera. A grasp at the line's
    centre always touches it; the imprint's edge shows where it is along the pads. The tray
    (fixed, known) fits the box with TRAY_CLEARANCE_M to spare, so an off-centre grasp puts the
    box on the tray's wall."""
    name = "search"
    instruction = "find the object in the dark and put it in the tray"
    max_steps = 85  # the expert takes up to 63
    always_dim = True
    obj_rgba = "0.52 0.42 0.32 1"  # the table's colour
    mu = 0.8  # grippier than the default box: a 0.6 box pushed off-centre tips over
    region_m = 0.025  # the box lies up to this far along x from the line's centre
    tray_xy = (0.1, 0.0)
    tray_clearance_m = 0.004
    hidden_keys = ("offset",)

    def objects_xml(self):
        hx, hy = (h + self.tray_clearance_m for h in self.obj_half[:2])
        wall, height = 0.003, 0.012
        geoms = [box_xml("tray_floor", (0, 0, 0.002), (hx + wall, hy + wall, 0.002),
                         "0.3 0.3 0.35 1")]
        for i, (px, py, sx, sy) in enumerate(((hx + wall / 2, 0, wall / 2, hy + wall),
                                              (-hx - wall / 2, 0, wall / 2, hy + wall),
                                              (0, hy + wall / 2, hx, wall / 2),
                                              (0, -hy - wall / 2, hx, wall / 2))):
            geoms.append(box_xml(f"tray_{i}", (px, py, height), (sx, sy, height),
                                 "0.3 0.3 0.35 1"))
        x, y = self.tray_xy
        return super().objects_xml() + f'<body name="tray" pos="{x} {y} 0">{"".join(geoms)}</body>'

    def sample(self, rng):
        return {"offset": rng.uniform(-self.region_m, self.region_m),
                "obj_y": rng.uniform(-0.005, 0.005),  # the closing pads centre it
                "start": rng.uniform(-0.02, 0.02, 2)}

    def place(self, env, s):
        # Darker than dim: a quarter of its light, so the box is lost in the camera's noise.
        env.model.vis.headlight.ambient[:] = env.model.vis.headlight.diffuse[:] = 0.03
        env.model.light_diffuse[:] = 0.025
        s["obj"] = np.array([s["offset"], s["obj_y"]])
        super().place(env, s)

    def imprint_offset(self, env):
        """Where the box's centre is along the pads (hand x, m), from the imprint's edges."""
        touched = (env.depth_maps() > 0).any(axis=(0, 1))  # (TAXELS,) columns along hand x
        if not touched.any():  # the noisy grasp missed the box: no edge to read, stay central
            return 0.0
        u = (np.arange(TAXELS) + 0.5) / TAXELS * 2 * PAD_HALF_M - PAD_HALF_M
        lo, hi = u[touched].min(), u[touched].max()
        if lo > u[0]:  # the box's -x edge is on the pad
            return lo + self.obj_half[0] - PAD_HALF_M / TAXELS
        if hi < u[-1]:
            return hi - self.obj_half[0] + PAD_HALF_M / TAXELS
        return 0.0

    def script(self, env, blind):
        xy = np.zeros(2)  # the line's centre
        grip = yield from self.grasp(env, xy, self.grip_n, blind)
        if not blind:  # read after the first grasp: the imprint's edge
            xy[0] += self.imprint_offset(env)
            z = self.obj_half[2]
            yield from self.move(env, [0.0, 0.0, z], -1.0, steps=2)  # let go
            yield from self.move(env, [*xy, z], -1.0)  # the pads pass beside the box
            yield from self.move(env, [*xy, z], grip, steps=4)
        yield from self.lift(env, xy, grip)
        yield from self.carry(env, np.array(self.tray_xy), grip)

    def success(self, env):
        obj, tray = env.data.body("obj").xpos, np.array(self.tray_xy)
        return bool(np.all(np.abs(obj[:2] - tray) < self.tray_clearance_m + 0.002)
                    and obj[2] < self.obj_half[2] + 0.006 and env.normal_force.max() < CONTACT_N)


# ----------------------------------------------------------------------------- registry
TASKS = {t.name: t for t in (
    InsertTask("peg", "insert the peg into the hole",
               plug=[("peg", (0, 0, 0), (0.01, 0.01, 0.03))], tip_z=-0.03,
               slots=[(0.0, 0.01, 0.01)], clearance_m=0.0015),
    InsertTask("usb", "plug the usb connector into the port",
               plug=[("usb", (0, 0, 0), (0.012, 0.004, 0.03))], tip_z=-0.03,
               slots=[(0.0, 0.012, 0.004)], clearance_m=0.0008, offset_max_m=0.006,
               yaw_max_rad=0.5, max_steps=50),
    InsertTask("power", "plug the power plug into the socket the right way round",
               plug=[("housing", (0, 0, 0), (0.012, 0.008, 0.015)),
                     ("prong_narrow", (-0.006, 0, -0.023), (0.0015, 0.003, 0.008)),
                     ("prong_wide", (0.006, 0, -0.023), (0.003, 0.003, 0.008))],
               tip_z=-0.031, slots=[(-0.006, 0.0015, 0.003), (0.006, 0.003, 0.003)],
               clearance_m=0.001, offset_max_m=0.006, yaw_max_rad=np.pi / 2, polarised=True,
               max_steps=70),
    LiftTask(), SortTask(), SearchTask(), PickControlTask())}


def make(name, **options):
    """The bare env of a task (no Gymnasium wrappers). Options: rgb_size, tactile_size, dim,
    max_steps, render_mode. gymnasium.make("TactileWAM/<name>-v0", **options) builds the same
    env inside Gymnasium's checking wrappers."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(sorted(TASKS))}")
    return TactileEnv(TASKS[name], **options)


# ----------------------------------------------------------------------------- demonstrations
NOISE_STD = 0.1  # executed-action noise on the used motion dims (labels stay clean)


def collect(task, episodes, seed, out_dir, noise_std=NOISE_STD, workers=1, **options):
    """Record expert demonstrations, one .npz per episode; returns the paths of all of them.

    The executed action is the expert's plus Gaussian noise (not on grip), while the stored
    label is the expert's own action at every visited state, so demos show corrections.
    Keys: rgb (T+1, H, W, 3) uint8, tactile (T+1, Ht, Wt, 3) uint8, state (T+1, 8) float32,
    action (T, 8) float32 expert labels zero-padded, executed (T, 8) float32, action_mask (8,),
    state_mask (8,) bool, instruction str, normal_force (T+1, 2) N, slip (T+1, 2) m/s,
    shear (T+1, 2, 2) m, depth (T+1, 2, TAXELS, TAXELS) m, success bool, seed int,
    control_hz int. Episode i uses reset seed and noise drawn from (seed, i): reproducible.
    Each file is written to a temporary name and renamed, so a killed collection leaves only
    whole episodes; run again, it skips them and gives the files of an uninterrupted run. Two
    runs collecting the same set side by side (a sweep's variants of one seed) leave each
    other's temporary files alone and write the same files.
    `workers` > 1 records episodes in that many processes; as each episode depends on (seed,
    i) alone, the files hold the same arrays as a serial collection's (tested).
    """
    from tqdm import tqdm

    os.makedirs(out_dir, exist_ok=True)
    for stale in glob.glob(os.path.join(out_dir, f"{task}_*.npz.tmp*")):
        if not _alive(int(stale.rsplit(".tmp", 1)[1])):  # a killed write, not another run's
            os.remove(stale)
    paths = [os.path.join(out_dir, f"{task}_{i:05d}.npz") for i in range(episodes)]
    todo = [i for i, p in enumerate(paths) if not os.path.exists(p)]
    job = functools.partial(_collect_episodes, task, seed, out_dir, noise_std, options)
    chunks = [todo[k : k + 10] for k in range(0, len(todo), 10)]  # an env per chunk
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"collect {task}")
    if workers > 1 and len(chunks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for done in pool.imap_unordered(job, chunks):
                bar.update(len(done))
    else:
        for chunk in chunks:
            bar.update(len(job(chunk)))
    bar.close()
    return paths


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process
    return True


def _collect_episodes(task, seed, out_dir, noise_std, options, indices):
    """Record episodes `indices` of a collection (see collect); returns their paths."""
    env = make(task, **options)
    noise_mask = env.action_mask.copy()
    noise_mask[6:] = False
    paths = []
    for i in indices:
        path = os.path.join(out_dir, f"{task}_{i:05d}.npz")
        paths.append(path)
        ep_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        noise_rng = np.random.default_rng([seed, i, 1])
        obs, info = env.reset(seed=ep_seed)
        policy = expert_policy(env)
        frames = {k: [obs[k]] for k in obs}
        contact = {k: [info[k]] for k in ("normal_force", "slip", "shear", "depth")}
        labels, executed = [], []
        done = False
        while not done:
            label = np.zeros(MODEL_ACTION_DIM, dtype=np.float32)
            label[:ACTION_DIM] = policy(obs)
            label *= env.action_mask
            act = label + noise_rng.normal(0.0, noise_std, MODEL_ACTION_DIM) * noise_mask
            act = np.clip(act, -1, 1).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(act)
            done = terminated or truncated
            labels.append(label)
            executed.append(act)
            for k in frames:
                frames[k].append(obs[k])
            for k in contact:
                contact[k].append(info[k])
        tmp = f"{path}.tmp{os.getpid()}"
        try:
            with open(tmp, "wb") as f:  # a file object: savez would append .npz to a name
                np.savez_compressed(
                    f, **{k: np.stack(v) for k, v in frames.items()},
                    **{k: np.stack(v).astype(np.float32) for k, v in contact.items()},
                    action=np.stack(labels), executed=np.stack(executed),
                    action_mask=env.action_mask, state_mask=env.state_mask,
                    instruction=np.str_(env.instruction), success=np.bool_(info["success"]),
                    seed=np.int64(ep_seed), control_hz=np.int64(CONTROL_HZ))
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    env.close()
    return paths


# ----------------------------------------------------------------------------- Gymnasium
# Every task as TactileWAM/<name>-v0. No TimeLimit wrapper: the env truncates at max_steps.
for _name in TASKS:
    gymnasium.register(f"TactileWAM/{_name}-v0", entry_point=f"{__name__}:make",
                       kwargs={"name": _name})
