"""The task suite: each Task's bodies, randomisation, hidden variables, success test and expert.

Imported by envs.py (import envs, not this file, first); tasks build their bodies with envs'
scene helpers and act through a TactileEnv.
"""
import numpy as np

from envs import (CONTACT_N, FINGER_KP, MAX_STEP_M, MAX_TURN_RAD, OBJ_ARMATURE, box_xml,
                  opening_to_grip, socket_xml)


def _quat_y(angle):
    return np.array([np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0])


def _quat_z(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


EXPERT_GAIN = 0.6  # fraction of the error corrected per step; 1.0 overshoots the actuator lag


def _clip_action(a):
    return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)


class Task:
    """A task: its bodies, randomisation, success test and privileged expert."""
    name = ""
    instruction = ""
    max_steps = 50
    action_dims = (0, 1, 2, 6)  # indices into [dx, dy, dz, droll, dpitch, dyaw, grip, pad]
    always_dim = False

    def objects_xml(self):
        raise NotImplementedError

    def sample(self, rng):
        """Draw the episode's hidden and visible parameters (a dict)."""
        raise NotImplementedError

    def place(self, env, state):
        raise NotImplementedError

    def success(self, env):
        raise NotImplementedError

    def expert(self, env, blind):
        raise NotImplementedError


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _gate(err, tol, width):
    """1 below tol, 0 above tol + width, linear between: smooth 'close enough'."""
    return float(np.clip(1 - (err - tol) / width, 0, 1))


class InsertTask(Task):
    """Insert a grasped plug into a socket. The plug starts grasped with a random in-hand offset
    along the pads and tilt about the pad normal: a millimetre or two on the camera, but the
    imprint's place and angle on the pads. The socket moves and turns a little (visible)."""
    socket_depth_m = 0.025
    insert_depth_m = 0.012  # success: the tip this far below the socket's top
    socket_range_m = 0.03
    hover_m = 0.012  # the tip waits this far above the socket until it is aligned

    def __init__(self, name, instruction, plug, tip_z, slots, clearance_m, offset_max_m=0.008,
                 tilt_max_rad=0.1, yaw_max_rad=0.0, polarised=False, max_steps=40):
        self.name, self.instruction, self.max_steps = name, instruction, max_steps
        self.plug = plug  # [(name, pos, half size)] boxes in the plug frame (its grasped part)
        self.tip_z = tip_z  # the plug's lowest point on its axis, in its frame
        self.slots = [(cx, hx + clearance_m, hy + clearance_m) for cx, hx, hy in slots]
        self.offset_max_m, self.tilt_max_rad = offset_max_m, tilt_max_rad
        self.yaw_max_rad, self.polarised = yaw_max_rad, polarised
        self.grasp_half_m = plug[0][2][1]  # the first box is held between the pads
        self.action_dims = (0, 1, 2, 4, 5, 6) if yaw_max_rad or polarised else (0, 1, 2, 4, 6)

    def objects_xml(self):
        boxes = "".join(box_xml(n, p, h, "0.9 0.5 0.1 1", mass="0.02") for n, p, h in self.plug)
        return (socket_xml("socket", self.slots, self.socket_depth_m) +
                f'<body name="plug"><freejoint name="plug"/>{boxes}</body>')

    def sample(self, rng):
        r = self.socket_range_m
        return {"socket": rng.uniform(-r, r, 2),
                "socket_yaw": rng.uniform(-self.yaw_max_rad, self.yaw_max_rad),
                "flip": int(rng.integers(2)) if self.polarised else 0,  # hidden polarity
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
        tip, socket = self.tip(env), env.data.body("socket").xpos
        inside = np.linalg.norm(tip[:2] - socket[:2]) < 0.005
        return bool(inside and tip[2] < self.socket_depth_m - self.insert_depth_m)

    def expert(self, env, blind):
        s = env.state
        yaw_goal = s["socket_yaw"] + (0.0 if blind else np.pi * s["flip"])

        def act(obs):
            hand, frame = env.hand_mat(), env.data.body("yaw_link").xmat.reshape(3, 3)
            if blind:  # nominal grasp: the plug centred on the pads and aligned with the hand
                tip, axis = env.tcp() + hand @ [0, 0, self.tip_z], hand[:, 2]
            else:
                tip, axis = self.tip(env), env.data.body("plug").xmat.reshape(3, 3)[:, 2]
            local = frame.T @ axis
            tilt = np.arctan2(local[0], local[2])  # plug axis from vertical, about hand y
            yaw_err = _wrap(yaw_goal - env.data.joint("yaw").qpos[0])
            err = env.data.body("socket").xpos[:2] - tip[:2]
            # Smooth gate: hover above the socket until aligned, then go down (no mode switch).
            aligned = (_gate(np.linalg.norm(err), 0.0005, 0.002) * _gate(abs(tilt), 0.01, 0.03)
                       * _gate(abs(yaw_err), 0.01, 0.03))
            z_goal = self.socket_depth_m + self.hover_m - aligned * (self.hover_m + 0.02)
            move = EXPERT_GAIN * np.array([err[0], err[1], z_goal - tip[2]]) / MAX_STEP_M
            return _clip_action([*move, 0, -EXPERT_GAIN * tilt / MAX_TURN_RAD,
                                 EXPERT_GAIN * yaw_err / MAX_TURN_RAD, 1])
        return act


class PickTask(Task):
    """A box on the table grasped from above; lift, sort and search differ in what is hidden.
    Its expert is a small state machine: approach, descend, close, lift (carry, lower,
    release)."""
    obj_half = (0.012, 0.015, 0.03)  # narrower than a pad, so the imprint has edges
    lift_z_m = 0.1  # TCP height of the lift
    place_z_m = 0.065  # TCP height when releasing over a bin
    grip_n = 2.0  # normal force per pad of the expert's grasp

    def objects_xml(self):
        geom = box_xml("obj", (0, 0, 0), self.obj_half, "0.8 0.75 0.2 1", mass="0.1",
                       priority="1")  # priority: the object's friction and softness rule
        joint = f'<joint name="obj" type="free" armature="{OBJ_ARMATURE}"/>'
        return f'<body name="obj">{joint}{geom}</body>'

    def place(self, env, s):
        env.set_gripper([*s["start"], self.lift_z_m])
        env.set_free("obj", [*s["obj"], self.obj_half[2]])

    def grip_for(self, force_n):
        """Grip command whose position target squeezes the object with force_n per pad."""
        return opening_to_grip(self.obj_half[1] - force_n / FINGER_KP)

    def held(self, env):
        """Lifted and still between the pads (not slid down them)."""
        tcp, obj = env.tcp(), env.data.body("obj").xpos
        return bool(tcp[2] > self.lift_z_m - 0.015 and abs(obj[2] - tcp[2]) < 0.01
                    and env.normal_force.min() > CONTACT_N)

    def plan(self, env, blind):
        """(grasp xy, grip force per pad, place xy or None) the expert acts on."""
        raise NotImplementedError

    def expert(self, env, blind):
        xy, force, place_xy = self.plan(env, blind)
        grip = self.grip_for(force)
        grasp_z = self.obj_half[2]
        mem = {"phase": "approach", "k": 0}

        def act(obs):
            tcp, p = env.tcp(), mem["phase"]
            goal, g = np.array([*xy, grasp_z + 0.05]), -1.0
            if p == "approach" and np.linalg.norm(tcp[:2] - xy) < 0.003:
                p = "descend"
            if p == "descend":
                goal[2] = grasp_z
                if abs(tcp[2] - grasp_z) < 0.003:
                    p = "close"
            if p == "close":
                goal[2], g, mem["k"] = grasp_z, grip, mem["k"] + 1
                if mem["k"] > 4:
                    p = "lift"
            if p == "lift":
                goal[2], g = self.lift_z_m, grip
                if place_xy is not None and tcp[2] > self.lift_z_m - 0.01:
                    p = "carry"
            if p in ("carry", "lower", "release"):
                goal, g = np.array([*place_xy, self.lift_z_m]), grip
                if p == "carry" and np.linalg.norm(tcp[:2] - place_xy) < 0.004:
                    p = "lower"
                if p in ("lower", "release"):
                    goal[2] = self.place_z_m
                    if abs(tcp[2] - self.place_z_m) < 0.004:
                        p = "release"
                if p == "release":
                    g = -1.0
            mem["phase"] = p
            move = EXPERT_GAIN * (goal - tcp) / MAX_STEP_M
            return _clip_action([*move, 0, 0, 0, g])
        return act


class LiftTask(PickTask):
    """Lift a fragile object of unknown mass and friction: too weak a grip lets it slip (the
    markers show it), too strong crushes it (success needs every pad force <= CRUSH_N)."""
    name = "lift"
    instruction = "lift the object without crushing or dropping it"
    max_steps = 40
    crush_n = 3.5
    mass_kg, friction = (0.05, 0.2), (0.35, 1.0)
    nominal = (0.08, 0.8)  # the catalogue object a blind policy assumes

    def sample(self, rng):
        return {"obj": rng.uniform(-0.02, 0.02, 2), "start": rng.uniform(-0.02, 0.02, 2),
                "mass": rng.uniform(*self.mass_kg), "mu": rng.uniform(*self.friction)}

    def place(self, env, s):
        b, (hx, hy, hz) = env.model.body("obj"), self.obj_half
        b.mass[0] = s["mass"]
        b.inertia[:] = s["mass"] / 3 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])
        env.model.geom("obj").friction[0] = s["mu"]
        super().place(env, s)

    def need_n(self, mass, mu):
        return 1.3 * mass * 9.81 / (2 * mu) + 0.2  # friction of two pads holds the weight

    def plan(self, env, blind):
        s = env.state
        force = self.need_n(*self.nominal) if blind else self.need_n(s["mass"], s["mu"])
        return env.data.body("obj").xpos[:2].copy(), min(force, self.crush_n - 0.4), None

    def success(self, env):
        return self.held(env) and env.peak_force <= self.crush_n


class SortTask(PickTask):
    """Look-alike objects of three stiffnesses: grasp, feel how far the gel sinks in, and place
    the object in the matching bin (soft: red, at -x; medium: green, at +y; hard: blue, at +x).
    A blind policy assumes the nominal (medium) object."""
    name = "sort"
    instruction = ("put the object in the red bin if it is soft, the green bin if it is medium, "
                   "the blue bin if it is hard")
    max_steps = 60
    bin_m = 0.11
    # (solref, solimp, bin centre, bin colour) per class; the object's contact params rule.
    classes = {"soft": ("0.03 1", "0.1 0.9 0.01", (-bin_m, 0), "0.8 0.2 0.2 1"),
               "medium": ("0.015 1", "0.5 0.95 0.004", (0, bin_m), "0.2 0.7 0.2 1"),
               "hard": ("0.01 1", "0.95 0.99 0.001", (bin_m, 0), "0.2 0.3 0.8 1")}

    def objects_xml(self):
        bins = "".join(self._bin_xml(n, c[2], c[3]) for n, c in self.classes.items())
        return super().objects_xml() + bins

    @staticmethod
    def _bin_xml(name, xy, rgba, half=0.04, wall=0.004, height=0.015):
        geoms = [box_xml(f"bin_{name}_floor", (0, 0, 0.002), (half, half, 0.002), rgba)]
        for i, (px, py, sx, sy) in enumerate(((half, 0, wall, half), (-half, 0, wall, half),
                                              (0, half, half, wall), (0, -half, half, wall))):
            geoms.append(box_xml(f"bin_{name}_{i}", (px, py, height), (sx, sy, height), rgba))
        return f'<body name="bin_{name}" pos="{xy[0]} {xy[1]} 0">{"".join(geoms)}</body>'

    def sample(self, rng):
        return {"obj": rng.uniform(-0.01, 0.01, 2), "start": rng.uniform(-0.02, 0.02, 2),
                "kind": list(self.classes)[int(rng.integers(len(self.classes)))]}

    def place(self, env, s):
        solref, solimp = self.classes[s["kind"]][:2]
        g = env.model.geom("obj")
        g.solref[:] = [float(v) for v in solref.split()]
        g.solimp[:3] = [float(v) for v in solimp.split()]
        super().place(env, s)

    def plan(self, env, blind):
        kind = "medium" if blind else env.state["kind"]
        place = np.array(self.classes[kind][2], dtype=float)
        return env.data.body("obj").xpos[:2].copy(), self.grip_n, place

    def success(self, env):
        obj = env.data.body("obj").xpos
        goal = np.array(self.classes[env.state["kind"]][2])
        return bool(np.all(np.abs(obj[:2] - goal) < 0.035) and obj[2] < 0.04
                    and env.normal_force.max() < CONTACT_N)


class SearchTask(PickTask):
    """Find and lift an object somewhere in a marked region, in dim light with a noisy camera:
    its place is known only roughly (the region), the pads feel where it is."""
    name = "search"
    instruction = "find the object in the dark region and lift it"
    max_steps = 40
    always_dim = True
    region_m = 0.05

    def sample(self, rng):
        return {"obj": rng.uniform(-self.region_m, self.region_m, 2),
                "start": rng.uniform(-0.02, 0.02, 2)}

    def plan(self, env, blind):
        xy = np.zeros(2) if blind else env.data.body("obj").xpos[:2].copy()
        return xy, self.grip_n, None

    def success(self, env):
        return self.held(env)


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
    LiftTask(), SortTask(), SearchTask())}
