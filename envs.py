"""The simulator of the visuo-tactile tasks (paper Sec. 5): MuJoCo scenes with a floating
parallel-jaw gripper, two GelSight-like pads and two RGB cameras, and TactileEnv, the
gymnasium.Env of one task. tasks.py holds the tasks, their experts and demos, and TASKS; it
builds on this file, which never imports it.

Conventions (all tasks)
  action  (7,) float in [-1, 1], out-of-range values clipped: [dx, dy, dz, droll, dpitch, dyaw,
          grip]. xyz are scaled to MAX_STEP_M per control step, angles to MAX_TURN_RAD; roll has
          no joint and is never used. grip is the absolute finger target: -1 fully open (pads
          OPEN_MAX_M from the centre), +1 closed (target CLOSED_M, past the centre); on an
          object the squeeze per pad is FINGER_KP * (object half-width - target).
          env.action_mask (8,) bool marks the dims a task uses; slot 8 pads the model's D_a = 8.
  obs     rgb (H, W, 3) uint8, [front | wrist] views; tactile (Ht, Wt, 3) uint8, [left | right]
          pads; state (8,) float32 [x, y, z, roll, pitch, yaw, opening, 0] (m, rad, m) with
          env.state_mask (8,) bool: the commanded targets (opening: both fingers' commanded
          distances from the centre line, negative when squeezing past it), not the loaded
          joints. Defaults rgb 32x64, tactile 32x64; 160x320 is the paper's.
  info    normal_force (2,) N, slip (2,) m/s (the object's slide over each pad), shear (2, 2) m
          (marker shift: slide plus the gel's stretch under load, u right, v down on each pad),
          depth (2, TAXELS, TAXELS) m, success bool.
  timing  every task: CONTROL_HZ = 10 control steps (= video and tactile frames) per second,
          SUBSTEPS physics steps of TIMESTEP_S each; env.max_steps bounds an episode.
  API     tasks.make(name, **options) -> TactileEnv(tasks.TASKS[name], **options);
          gymnasium.make("TactileWAM/<name>-v0", **options) (registered by importing tasks)
          builds it inside Gymnasium's checking wrappers.
          env.reset(seed=None, options=None) -> (obs, info) (options is unused);
          env.step(action) -> (obs, reward, terminated, truncated, info), reward = success,
          terminated on success. The same seed replays the same episode bit for bit.
"""
import functools
import operator
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import
# Mesa's software rasterizer (llvmpipe, the headless fallback) renders a 32x32 view faster on
# the calling thread than by handing its few tiles to worker threads (x1.6-1.9 env steps/s),
# with the same pixels; it must be set before the first GL context.
os.environ.setdefault("LP_NUM_THREADS", "0")

import cv2
import gymnasium
import mujoco
import numpy as np

ACTION_DIM = 7  # what a policy outputs
MODEL_ACTION_DIM = 8  # the model's D_a; actions are zero-padded to it
STATE_DIM = 8
MAX_STEP_M = 0.01  # xyz displacement of the target per control step at |a| = 1
MAX_TURN_RAD = 0.1  # pitch / yaw rotation of the target per control step at |a| = 1
LEASH_M, LEASH_RAD = 0.02, 0.2  # targets stay this close to the joints, so forces stay bounded
VERSION = 5  # of the tasks and sensors; cached demos are keyed by it, so bump it on a change
TIMESTEP_S = 0.004
NOSLIP_ITERATIONS = 30  # suppress the creep of soft friction, which moves a held box by its load
CONTROL_HZ = 10
SUBSTEPS = round(1.0 / (CONTROL_HZ * TIMESTEP_S))
SETTLE_STEPS = 50  # physics steps after a reset so a grasped object comes to rest

PAD_HALF_M = 0.015  # pads are 3 x 3 cm
PAD_THICK_M = 0.003  # half-thickness of the pad box
OPEN_MAX_M = 0.045  # distance of each pad from the centre line at grip = -1
CLOSED_M = -0.01  # target at grip = +1: past the centre, so even thin objects are squeezed
FINGER_SPEED_MPS = 0.12  # finger targets move at most this fast (no impacts on closing)
FINGER_RATE_M = FINGER_SPEED_MPS * TIMESTEP_S
FINGER_KP = 300.0  # N/m: the grip force per metre of finger overlap
TAXELS = 20  # taxel grid per pad (TAXELS x TAXELS)
DEPTH_REF_M = 0.002  # depth that maps to the full imprint height in the image
SHEAR_MAX_M = 0.002  # markers saturate here: beyond it the gel slips instead of stretching
GEL_SHEAR_M_PER_N = 0.001  # marker shift per newton of tangential load (the gel's compliance)
CONTACT_N = 0.05  # a pad is in contact above this normal force
GEL_SOLIMP = "0.2 0.95 0.004"  # wide: penetration grows with force (a deeper imprint)
GUARD_X_M = 0.026  # the finger guard's plane, in front of the widest in-hand offset
OBJ_ARMATURE = 5e-5  # kg m^2 on a picked object's free joint: keeps light boxes stable
WORKSPACE_M = np.array([[-0.2, -0.2, 0.012], [0.2, 0.2, 0.3]])  # TCP target limits

# State layout: the same for every task; roll (slot 3) and slot 7 are padding.
STATE_MASK = np.array([1, 1, 1, 0, 1, 1, 1, 0], dtype=bool)
GRIPPER_JOINTS = ("x", "y", "z", "pitch", "yaw")


# ----------------------------------------------------------------------------- scene XML
def _header_xml(dim):
    light = 0.12 if dim else 0.6  # dim=True darkens the scene (camera noise is added too)
    return f"""
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP_S}" integrator="implicitfast" cone="elliptic" impratio="10"
        noslip_iterations="{NOSLIP_ITERATIONS}"/>
<visual>
  <quality shadowsize="0" offsamples="0"/>
  <headlight ambient="{light / 3:.3f} {light / 3:.3f} {light / 3:.3f}"
             diffuse="{light:.3f} {light:.3f} {light:.3f}" specular="0 0 0"/>
  <global offwidth="640" offheight="480"/>
</visual>
<default>
  <geom friction="0.8 0.01 0.001" solref="0.01 1"/>
  <default class="pad">
    <!-- wide solimp: penetration grows with force, so a harder press leaves a deeper imprint -->
    <geom friction="1.2 0.02 0.001" condim="4" solimp="{GEL_SOLIMP}" solref="0.01 1"
          rgba="0.85 0.85 0.8 1"/>
  </default>
</default>
<asset>
  <mesh name="plate" builtin="plate" params="{TAXELS} {TAXELS}"
        scale="{PAD_HALF_M} {PAD_HALF_M} 0.001"/>
  <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3"
           width="64" height="64"/>
  <material name="table" texture="grid" texrepeat="6 6"/>
  <texture name="sky" type="skybox" builtin="flat" rgb1="0.35 0.4 0.45" width="8" height="8"/>
</asset>"""


def _finger_xml(side, sign):
    # The joint value is the pad's distance from the centre line; the sensing plate lies on the
    # pad's inner face and senses along its geom's -z, which must point at the centre line.
    quat = "0.70711 -0.70711 0 0" if sign > 0 else "0.70711 0.70711 0 0"
    return f"""
      <body name="finger_{side}" gravcomp="1">
        <joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {OPEN_MAX_M}"
               armature="0.05" damping="2"/>
        <geom name="pad_{side}" class="pad" type="box" pos="0 {sign * PAD_THICK_M} 0"
              size="{PAD_HALF_M} {PAD_THICK_M} {PAD_HALF_M}" mass="0.05"/>
        <geom name="link_{side}" type="box" pos="0 {sign * (2 * PAD_THICK_M + 0.003)} 0.025"
              size="0.016 0.003 0.04" mass="0.05" rgba="0.3 0.3 0.35 1"/>
        <geom name="tactile_{side}" type="mesh" mesh="plate" contype="0" conaffinity="0"
              group="3" quat="{quat}"/>
      </body>"""


def _gripper_xml():
    # Nested links so every joint axis is unambiguous: world xyz slides, then yaw, then pitch.
    # The hand frame's origin is the tool centre point (TCP) midway between the pads.
    inertial = '<inertial pos="0 0 0" mass="0.2" diaginertia="1e-3 1e-3 1e-3"/>'
    return f"""
  <body name="base" gravcomp="1">
    {inertial}
    <joint name="x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="5"/>
    <joint name="y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="5"/>
    <joint name="z" type="slide" axis="0 0 1" range="-0.05 0.4" damping="5"/>
    <body name="yaw_link" gravcomp="1">
      {inertial}
      <joint name="yaw" type="hinge" axis="0 0 1" range="-3.3 3.3" armature="0.01"/>
      <body name="hand" gravcomp="1">
        <joint name="pitch" type="hinge" axis="0 1 0" range="-0.6 0.6" armature="0.01"/>
        <geom name="palm" type="box" pos="0 0 0.07" size="0.02 0.06 0.008" mass="0.3"
              rgba="0.3 0.3 0.35 1"/>
        <camera name="wrist" pos="0.07 0 0.08" xyaxes="0 1 0 -0.12 0 0.07" fovy="70"/>
        <!-- Finger guard: hides the grasped part from the wrist camera as a finger housing
             would (the socket or table around it stays in view); visual only. -->
        <geom name="guard" type="box" pos="{GUARD_X_M} 0 0.022" size="0.002 0.014 0.037"
              contype="0" conaffinity="0" mass="0" rgba="0.3 0.3 0.35 1"/>
        {_finger_xml("left", 1)}
        {_finger_xml("right", -1)}
      </body>
    </body>
  </body>"""


def _actuator_xml():
    # Stiff, as an industrial arm: a held load or a contact moves the joints by a tenth of a
    # millimetre or less, below a camera pixel, so the cameras cannot read the load either.
    slide = 'kp="20000" kv="280" forcerange="-40 40"'
    hinge = 'kp="200" kv="3" forcerange="-3 3"'
    finger = f'kp="{FINGER_KP}" kv="10" forcerange="-20 20"'
    return f"""
<actuator>
  <position name="x" joint="x" {slide}/>
  <position name="y" joint="y" {slide}/>
  <position name="z" joint="z" {slide}/>
  <position name="pitch" joint="pitch" {hinge}/>
  <position name="yaw" joint="yaw" {hinge}/>
  <position name="finger_left" joint="finger_left" {finger}/>
  <position name="finger_right" joint="finger_right" {finger}/>
</actuator>"""


def scene_xml(objects_xml, dim=False):
    """The full MJCF: table, lights, cameras, gripper, then the task's bodies."""
    return f"""<mujoco model="tactile_wam">{_header_xml(dim)}
<worldbody>
  <light name="sun" pos="0.2 -0.3 0.8" dir="-0.2 0.3 -0.8" directional="true"
         diffuse="{0.1 if dim else 0.5} {0.1 if dim else 0.5} {0.1 if dim else 0.5}"/>
  <geom name="table" type="box" pos="0 0 -0.02" size="0.35 0.35 0.02" material="table"/>
  <camera name="front" pos="0 -0.3 0.22" xyaxes="1 0 0 0 0.25 0.4" fovy="45"/>
  {_gripper_xml()}
  {objects_xml}
</worldbody>
<contact><exclude body1="finger_left" body2="finger_right"/></contact>
<sensor>
  <tactile name="tactile_left" geom="tactile_left" mesh="plate"/>
  <tactile name="tactile_right" geom="tactile_right" mesh="plate"/>
</sensor>{_actuator_xml()}
</mujoco>"""


def box_xml(name, pos, size, rgba, **attrs):
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    p = " ".join(f"{v:.5g}" for v in pos)
    s = " ".join(f"{v:.5g}" for v in size)
    return f'<geom name="{name}" type="box" pos="{p}" size="{s}" rgba="{rgba}" {extra}/>'


def socket_xml(name, slots, depth, outer=0.04, rgba="0.2 0.35 0.8 1", extra=""):
    """A static block of half size `outer` with rectangular through-slots down to the table.

    slots: [(centre_x, half_x, half_y)], sorted by x, centred on y = 0. The block is tiled by
    full-width boxes between the slots and two boxes beside each slot. extra: more geoms of
    the block's body (a marking).
    """
    geoms, x0, z = [], -outer, depth / 2
    for i, (cx, hx, hy) in enumerate(slots):
        if cx - hx > x0:
            geoms.append(box_xml(f"{name}_{i}a", ((x0 + cx - hx) / 2, 0, z),
                                 ((cx - hx - x0) / 2, outer, z), rgba))
        wy = (outer - hy) / 2
        for side, sign in (("b", 1), ("c", -1)):
            geoms.append(box_xml(f"{name}_{i}{side}", (cx, sign * (hy + wy), z), (hx, wy, z), rgba))
        x0 = cx + hx
    geoms.append(box_xml(f"{name}_end", ((x0 + outer) / 2, 0, z), ((outer - x0) / 2, outer, z),
                         rgba))
    return f'<body name="{name}">{"".join(geoms)}{extra}</body>'


# ----------------------------------------------------------------------------- tactile image
GEL_RGB = np.array([0.42, 0.45, 0.55], dtype=np.float32)  # background gel colour
# Three coloured lights around the gel (direction in (u, v, out-of-pad), RGB), as in Taxim.
GEL_LIGHTS = [
    (np.array([0.8, 0.0, 0.6]), np.array([0.9, 0.15, 0.1])),
    (np.array([-0.4, 0.7, 0.6]), np.array([0.1, 0.9, 0.2])),
    (np.array([-0.4, -0.7, 0.6]), np.array([0.1, 0.2, 0.9])),
]
_LIGHT_DIRS = np.stack([d / np.linalg.norm(d) for d, _ in GEL_LIGHTS]).astype(np.float32)
_LIGHT_RGB = np.stack([c for _, c in GEL_LIGHTS]).astype(np.float32)
MARKER_GRID = 6  # markers per side of a pad
MARKER_RGB = np.array([0.08, 0.08, 0.1], dtype=np.float32)


@functools.lru_cache(maxsize=8)
def _pixel_grid(height, width):
    return np.mgrid[0:height, 0:width].astype(np.float32)


def gel_image(depth, shear_px, height, width):
    """GelSight-like RGB image of one pad.

    depth: (n, n) penetration in metres (row 0 = top of the pad, column 0 = its -u edge);
    shear_px: (2,) marker displacement (u, v) in pixels inside the contact. Returns (H, W, 3)
    uint8. The smoothed height map gives normals that colour lights shade; markers are dark
    dots displaced by the shear where the gel touches.
    """
    if not depth.any():  # no contact: the shear moves no marker, the image is the resting gel
        return _resting_gel(height, width).copy()
    return _gel_pixels(depth, shear_px, height, width)


@functools.lru_cache(maxsize=8)
def _resting_gel(height, width):
    return _gel_pixels(np.zeros((TAXELS, TAXELS)), np.zeros(2), height, width)


def resting_tactile(height, width):
    """The touch observation (H, W, 3) with nothing in contact: both pads' resting gels."""
    return np.concatenate([_resting_gel(height, width // 2)] * 2, axis=1)


def _gel_pixels(depth, shear_px, height, width):
    h = cv2.resize(depth.astype(np.float32) / DEPTH_REF_M, (width, height),
                   interpolation=cv2.INTER_LINEAR)
    sigma = 0.03 * width
    h = cv2.GaussianBlur(h, (0, 0), sigma) if h.any() else h
    gv, gu = np.gradient(h)
    gu, gv = gu * (width * 0.15), gv * (width * 0.15)  # slopes in pad units, resolution-free
    norm = np.sqrt(gu ** 2 + gv ** 2 + 1.0)
    normal = np.stack([-gu / norm, -gv / norm, 1.0 / norm], axis=-1)  # (H, W, 3)
    shade = normal @ _LIGHT_DIRS.T - _LIGHT_DIRS[:, 2]  # (H, W, lights), zero on a flat gel
    img = GEL_RGB + 0.6 * shade @ _LIGHT_RGB - 0.12 * np.clip(h, 0, 2)[..., None]
    # Markers: sample the lattice at the back-displaced pixel, weighted by the contact mask.
    mask = np.clip(h * 4.0, 0, 1)
    vv, uu = _pixel_grid(height, width)
    pitch_u, pitch_v = width / MARKER_GRID, height / MARKER_GRID
    du = ((uu - shear_px[0] * mask) % pitch_u) - pitch_u / 2
    dv = ((vv - shear_px[1] * mask) % pitch_v) - pitch_v / 2
    radius = max(0.7, 0.025 * width)
    dot = np.clip(radius + 0.5 - np.sqrt(du ** 2 + dv ** 2), 0, 1)[..., None]
    img = img * (1 - dot) + MARKER_RGB * dot
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


# ----------------------------------------------------------------------------- environment
class Views:
    """The camera renderer of every env of one scene XML in this process: mujoco.Renderer's
    steps (update the scene, render offscreen, read the pixels, flip them) on one GL context
    per process, with one MjvScene and MjrContext per scene. Setting them up costs about 0.2 s
    in a fresh GL context and 25-30 ms in the shared one (mostly the scene's 10000 geom
    slots), which fifty envs side by side in an evaluation (or a test suite's hundreds) would
    pay each. Every render is read back before the next one starts, so envs sharing them get
    the pixels mujoco.Renderer gives (tested). The context holds the first model's meshes and
    textures: tasks change bodies, masses and lights per episode, which the scene reads from
    each env's own model, never those assets."""

    _gl = None  # the process's offscreen GL context, made on first use
    _shared = {}  # scene XML -> its Views

    @classmethod
    def of(cls, xml, model):
        if xml not in cls._shared:
            cls._shared[xml] = cls(model)
        return cls._shared[xml]

    def __init__(self, model):
        if Views._gl is None:
            Views._gl = mujoco.GLContext(64, 64)  # we draw into the context's offscreen buffer
        Views._gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.option = mujoco.MjvOption()
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)

    def render(self, model, data, camera: str, height: int, width: int) -> np.ndarray:
        if width > self.context.offWidth or height > self.context.offHeight:
            raise ValueError(f"a {height}x{width} view exceeds the offscreen buffer "
                             f"({self.context.offHeight}x{self.context.offWidth}); raise "
                             f"<visual><global offwidth offheight> in the scene XML")
        cam = mujoco.MjvCamera()
        cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, model.camera(camera).id
        mujoco.mjv_updateScene(model, data, self.option, None, cam, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        Views._gl.make_current()  # another renderer may have made its own context current
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        rect = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(rect, self.scene, self.context)
        out = np.empty((height, width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(out, None, rect, self.context)
        return np.flipud(out)


class TactileEnv(gymnasium.Env):
    """A Gymnasium env of one task (see module docstring for spaces and units).

    task: a tasks.Task (tasks.make builds one by name). render() returns the noise-free
    [front | wrist] views above the [left | right] pads, (H + Ht', W, 3) uint8.
    """
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task, rgb_size=(32, 64), tactile_size=(32, 64), dim=False, max_steps=None,
                 render_mode="rgb_array"):
        for name, size in (("rgb_size", rgb_size), ("tactile_size", tactile_size)):
            if len(size) != 2 or size[1] % 2 or min(size) < 8:
                raise ValueError(f"{name} must be (H, W) with even W and H, W >= 8, got {size}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.task = task
        self.dim = dim or task.always_dim
        self.rgb_size, self.tactile_size = tuple(rgb_size), tuple(tactile_size)
        self.render_mode = render_mode
        self._xml = scene_xml(task.objects_xml(), self.dim)
        self.model = mujoco.MjModel.from_xml_string(self._xml)
        self.data = mujoco.MjData(self.model)
        self.instruction = task.instruction
        self.action_dim = ACTION_DIM
        self.action_mask = np.zeros(MODEL_ACTION_DIM, dtype=bool)
        self.action_mask[list(task.action_dims)] = True
        self.state_mask = STATE_MASK.copy()
        self.max_steps = max_steps or task.max_steps
        self.control_hz = CONTROL_HZ
        self._pads = [self._pad_layout(side) for side in ("left", "right")]
        self._qadr = {j: self.model.joint(j).qposadr[0] for j in GRIPPER_JOINTS}
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        image = functools.partial(gymnasium.spaces.Box, 0, 255, dtype=np.uint8)
        self.observation_space = gymnasium.spaces.Dict({
            "rgb": image((*self.rgb_size, 3)), "tactile": image((*self.tactile_size, 3)),
            "state": gymnasium.spaces.Box(*self._state_bounds(), dtype=np.float32)})
        self.reset()

    def _state_bounds(self):
        """(low, high) of `state`: the joint ranges, widened because MuJoCo's limits are soft."""
        margin = 0.05  # m or rad
        ranges = [self.model.joint(j).range for j in GRIPPER_JOINTS]
        low = [*(r[0] for r in ranges[:3]), -1.0, ranges[3][0], ranges[4][0], 0.0, -1.0]
        high = [*(r[1] for r in ranges[:3]), 1.0, ranges[3][1], ranges[4][1], 2 * OPEN_MAX_M, 1.0]
        return (np.float32(low) - margin, np.float32(high) + margin)

    # -- layout helpers -----------------------------------------------------------------------
    def _pad_layout(self, side):
        """Indices that arrange the sensor's vertex readings into a (row, column) pad image."""
        m = self.model
        geom = m.geom(f"tactile_{side}")
        mesh = m.mesh("plate")
        vert = m.mesh_vert[mesh.vertadr[0]:mesh.vertadr[0] + mesh.vertnum[0]]
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, geom.quat)
        local = geom.pos + vert @ mat.reshape(3, 3).T  # vertex positions in the finger frame
        col = np.argsort(np.argsort(local[:, 0])) // TAXELS  # rank along hand +x = image u
        row = np.argsort(np.argsort(-local[:, 2])) // TAXELS  # rank along hand -z = image v
        order = np.zeros((TAXELS, TAXELS), dtype=int)
        order[row, col] = np.arange(len(vert))
        return {"geom": m.geom(f"pad_{side}").id, "sensor": f"tactile_{side}",
                "body": m.body(f"finger_{side}").id, "order": order, "taxels": local[order]}

    # -- reset / step -------------------------------------------------------------------------
    def reset(self, seed=None, options=None):
        super().reset(seed=None if seed is None else operator.index(seed))
        self.rng = self.np_random  # one generator: Gymnasium's checks inspect np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.t = 0
        self.state = self.task.sample(self.rng)  # the episode's randomisation (privileged)
        self.task.place(self, self.state)
        self.target = np.array([d.qpos[self._qadr[j]] for j in GRIPPER_JOINTS])
        self.grip = self.state.get("grip0", -1.0)
        self._apply_ctrl()
        d.actuator("finger_left").ctrl[0] = d.actuator("finger_right").ctrl[0] = (
            d.joint("finger_left").qpos[0])  # fingers start where the task put them
        mujoco.mj_forward(m, d)
        self._physics(SETTLE_STEPS)
        self._anchors = [None, None]
        self.peak_force = 0.0  # largest pad force at a control step this episode
        self._shear = np.zeros((2, 2))
        self._slide = np.zeros((2, 2))  # the object's slide over each pad since contact began
        self._contact_info()
        obs = self._obs()
        return obs, self._info()

    def step(self, action):
        action = np.asarray(action)
        if action.dtype.kind not in "iuf":
            raise ValueError(f"action must be real numbers (float32 in [-1, 1]), got dtype "
                             f"{action.dtype}")
        if action.shape not in ((ACTION_DIM,), (MODEL_ACTION_DIM,)):
            raise ValueError(f"action must have shape ({ACTION_DIM},) or the zero-padded "
                             f"({MODEL_ACTION_DIM},), got {action.shape}")
        action = action.astype(np.float64)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action has non-finite values (NaN or inf): "
                             f"action={action.tolist()}")
        a = np.clip(action[:ACTION_DIM], -1.0, 1.0) * self.action_mask[:ACTION_DIM]
        d = self.data
        q = np.array([d.qpos[self._qadr[j]] for j in GRIPPER_JOINTS])
        delta = np.concatenate([a[:3] * MAX_STEP_M, a[[4, 5]] * MAX_TURN_RAD])
        leash = np.array([LEASH_M] * 3 + [LEASH_RAD] * 2)
        self.target = np.clip(self.target + delta, q - leash, q + leash)
        self.target[:3] = np.clip(self.target[:3], WORKSPACE_M[0], WORKSPACE_M[1])
        self.target[3] = np.clip(self.target[3], -0.5, 0.5)
        self.target[4] = np.clip(self.target[4], -3.2, 3.2)
        if self.action_mask[6]:
            self.grip = float(a[6])
        self._apply_ctrl()
        self._physics(SUBSTEPS)
        self.t += 1
        self._contact_info()
        obs, info = self._obs(), self._info()
        terminated = bool(info["success"])
        truncated = self.t >= self.max_steps and not terminated
        return obs, float(terminated), terminated, truncated, info

    def _physics(self, n):
        # The tactile sensors cost more than the physics: evaluate them once per control step.
        m, d = self.model, self.data
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
        fl, fr = d.actuator("finger_left").ctrl, d.actuator("finger_right").ctrl
        for _ in range(n):
            # min/max: np.clip on a scalar costs 4 us, a sixth of the substep's physics
            fl[0] += min(max(self._finger_goal - fl[0], -FINGER_RATE_M), FINGER_RATE_M)
            fr[0] = fl[0]
            mujoco.mj_step(m, d)
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        mujoco.mj_forward(m, self.data)

    def _apply_ctrl(self):
        d = self.data
        for j, v in zip(GRIPPER_JOINTS, self.target):
            d.actuator(j).ctrl[0] = v
        self._finger_goal = grip_to_opening(self.grip)

    # -- contact ground truth -----------------------------------------------------------------
    def _contact_info(self):
        """Normal force per pad, the body it touches, and the gel shear since contact began."""
        m, d = self.model, self.data
        force = np.zeros(2)
        load = np.zeros((2, 3))  # tangential force of the object on each pad, world frame
        touched = [None, None]
        best = np.zeros(2)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            for k, pad in enumerate(self._pads):
                if pad["geom"] in (c.geom1, c.geom2):
                    mujoco.mj_contactForce(m, d, i, f6)
                    force[k] += f6[0]
                    sign = 1.0 if c.geom2 == pad["geom"] else -1.0  # f6 acts on geom2
                    load[k] += sign * (f6[1] * c.frame[3:6] + f6[2] * c.frame[6:9])
                    other = c.geom2 if c.geom1 == pad["geom"] else c.geom1
                    if f6[0] > best[k]:
                        best[k], touched[k] = f6[0], m.geom_bodyid[other]
        prev_slide = self._slide.copy()
        hand_mat = d.body("hand").xmat.reshape(3, 3)
        load_uv = (load @ hand_mat) * [1, 0, -1]  # hand frame: u = +x, v = -z
        self.shear_force = load_uv[:, [0, 2]] * (force >= CONTACT_N)[:, None]
        for k, pad in enumerate(self._pads):
            if force[k] < CONTACT_N or touched[k] is None:
                self._anchors[k] = None  # markers return to rest when contact ends
                self._shear[k] = self._slide[k] = 0.0
                continue
            b, centre = touched[k], d.geom(pad["geom"]).xpos
            if self._anchors[k] is None or self._anchors[k][0] != b:
                # Anchor one gel point to the object and one to the pad at contact onset.
                self._anchors[k] = (b, self._to_local(b, centre),
                                    self._to_local(pad["body"], centre))
                prev_slide[k] = 0.0
            _, p_obj, p_pad = self._anchors[k]
            rel = self._to_world(b, p_obj) - self._to_world(pad["body"], p_pad)
            local = hand_mat.T @ rel  # hand frame: u = +x, v = -z
            # The gel stretches with the load it carries, and slides with the object.
            self._slide[k] = [local[0], -local[2]]
            stretch = self._slide[k] + GEL_SHEAR_M_PER_N * self.shear_force[k]
            self._shear[k] = np.clip(stretch, -SHEAR_MAX_M, SHEAR_MAX_M)
        self.normal_force = force
        self.peak_force = max(getattr(self, "peak_force", 0.0), float(force.max()))
        # Slip: how fast the object slides over the gel (past the markers' range too).
        self.slip = np.linalg.norm(self._slide - prev_slide, axis=1) * CONTROL_HZ

    def _to_local(self, body, p):
        d = self.data
        return d.xmat[body].reshape(3, 3).T @ (p - d.xpos[body])

    def _to_world(self, body, p):
        d = self.data
        return d.xpos[body] + d.xmat[body].reshape(3, 3) @ p

    def depth_maps(self):
        """(2, TAXELS, TAXELS) penetration depth in metres, [left, right], with the task's
        surface texture."""
        n, d = TAXELS * TAXELS, self.data
        depth = np.stack([d.sensor(p["sensor"]).data[:n][p["order"]] for p in self._pads])
        return self.task.texture(self, depth)

    def taxel_positions(self):
        """(2, TAXELS, TAXELS, 3) world positions of the taxels, laid out as depth_maps()."""
        d = self.data
        return np.stack([d.xpos[p["body"]] + p["taxels"] @ d.xmat[p["body"]].reshape(3, 3).T
                         for p in self._pads])

    # -- observations -------------------------------------------------------------------------
    def _obs(self):
        return {"rgb": self.render_rgb(), "tactile": self.render_tactile(),
                "state": self.proprio()}

    def proprio(self):
        """What a position-controlled arm reports: its commanded joint targets. The joints
        themselves deflect under a held load by amounts no real encoder would resolve, and the
        fingers stop wherever the object's width and softness let them; both would leak what
        only touch should reveal."""
        q = dict(zip(GRIPPER_JOINTS, self.target))
        d = self.data
        opening = d.actuator("finger_left").ctrl[0] + d.actuator("finger_right").ctrl[0]
        return np.array([q["x"], q["y"], q["z"], 0.0, q["pitch"], q["yaw"], opening, 0.0],
                        dtype=np.float32)

    def hidden(self):
        """The episode's hidden variables: what only touch should reveal and what the expert's
        labels depend on, as {name: float} (categories as int)."""
        return self.task.hidden(self.state)

    def render_rgb(self, noise=True):
        h, w = self.rgb_size
        views = Views.of(self._xml, self.model)
        rgb = np.concatenate([views.render(self.model, self.data, cam, h, w // 2)
                              for cam in ("front", "wrist")], axis=1)
        if self.dim and noise:  # sensor noise of a dark exposure
            noise = self.rng.normal(0.0, 8.0, rgb.shape)
            rgb = np.clip(rgb + noise, 0, 255).astype(np.uint8)
        return rgb

    def render_tactile(self):
        h, w = self.tactile_size
        depth = self.depth_maps()
        px = np.array([w / 2, h]) / (2 * PAD_HALF_M)  # metres -> pixels on one pad
        return np.concatenate([gel_image(depth[k], self._shear[k] * px, h, w // 2)
                               for k in range(2)], axis=1)

    def _info(self):
        return {"normal_force": self.normal_force.astype(np.float32),
                "slip": self.slip.astype(np.float32),
                "shear": self._shear.astype(np.float32),
                "depth": self.depth_maps().astype(np.float32),
                "success": bool(self.task.success(self)), "t": self.t}

    def render(self):
        """Gymnasium's rgb_array frame; noise-free, so rendering never moves the episode's rng."""
        if self.render_mode is None:
            return None
        rgb, tactile = self.render_rgb(noise=False), self.render_tactile()
        height = round(tactile.shape[0] * rgb.shape[1] / tactile.shape[1])
        tactile = cv2.resize(tactile, (rgb.shape[1], height), interpolation=cv2.INTER_NEAREST)
        return np.concatenate([rgb, tactile])

    # -- helpers for tasks and experts ----------------------------------------------------------
    def set_gripper(self, xyz, yaw=0.0, pitch=0.0, opening=OPEN_MAX_M):
        d = self.data
        for j, v in zip(GRIPPER_JOINTS, (*xyz, pitch, yaw)):
            d.qpos[self._qadr[j]] = v
        d.joint("finger_left").qpos[0] = opening
        d.joint("finger_right").qpos[0] = opening

    def set_free(self, joint, pos, quat=(1, 0, 0, 0)):
        self.data.joint(joint).qpos[:] = np.concatenate([pos, quat])

    def tcp(self):
        return self.data.body("hand").xpos.copy()

    def hand_mat(self):
        return self.data.body("hand").xmat.reshape(3, 3).copy()


def grip_to_opening(grip):
    """Finger target (distance of each pad from the centre line, m) of a grip command."""
    return OPEN_MAX_M * (1.0 - grip) / 2.0 + CLOSED_M * (1.0 + grip) / 2.0


def opening_to_grip(opening):
    return float(np.clip((OPEN_MAX_M + CLOSED_M - 2 * opening) / (OPEN_MAX_M - CLOSED_M), -1, 1))


def expert_policy(env, blind=False):
    """Scripted expert on privileged state: a callable obs -> action (7,) float32. blind=True
    uses nominal values for what only touch reveals (in-hand pose, slip, stiffness, hidden
    position)."""
    return env.task.expert(env, blind)
