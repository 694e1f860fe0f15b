"""The MuJoCo simulator behind the :class:`common.robot.Robot` interface.

``SimRobot`` owns one task scene: ``command`` sets the end-effector pose target and gripper,
``advance`` runs one control period (IK update, then ``physics_per_control`` physics steps),
``observe`` returns the task observation (low-dim vector, and camera images when enabled).
Episode bookkeeping lives here too: time limit, success, failure, arm-obstacle collisions.
"""

from __future__ import annotations

import os

# Headless offscreen rendering; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

from common.geometry import rot6d_to_matrix
from common.robot import Observation, Robot, RobotState, check_action
from services.robot_sim.arm import ArmConfig, ArmController
from services.robot_sim.render import Renderers, ensure_gl_backend
from services.robot_sim.tasks import make_task
from services.robot_sim.tasks.base import TaskEpisode

CAMERAS = ("ext0", "ext1", "wrist")
#: contact onsets whose tick an episode keeps (a stall pressing on an obstacle makes dozens)
MAX_ONSETS_LOGGED = 500


class SimRobot(TaskEpisode, Robot):
    """A simulated Panda-like arm doing one task.

    Args:
        task_name: ``pick_place``, ``cup_transfer``, ``peg_insertion`` or ``box_organizing``.
        seed: seed of the first episode (``reset(seed)`` starts another).
        obstacles: add the unseen-obstacles variant's obstacles.
        images: render ``cameras`` into every observation.
        cameras: camera names (subset of ``ext0``, ``ext1``, ``wrist``).
        image_size: square image side in pixels.
        n_obstacles: 1 (pillar across the carry path) or 2 (plus a block on the approach path).
        viewer: open a MuJoCo passive viewer (only when a display exists).
    """

    control_hz = 100.0
    physics_per_control = 5

    def __init__(
        self,
        task_name: str,
        seed: int = 0,
        obstacles: bool = False,
        images: bool = False,
        cameras: tuple[str, ...] = CAMERAS,
        image_size: int = 96,
        n_obstacles: int = 1,
        arm_cfg: ArmConfig = ArmConfig(),
        viewer: bool = False,
    ):
        for c in cameras:
            if c not in CAMERAS:
                raise ValueError(f"cameras: unknown camera {c!r} (known: {CAMERAS})")
        if image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        self.task_name = task_name
        self.task = make_task(task_name, obstacles=obstacles, n_obstacles=n_obstacles, arm_cfg=arm_cfg)
        self.xml = self.task.build_xml()  # the generated MJCF (save it to inspect the scene)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        if abs(self.model.opt.timestep * self.physics_per_control * self.control_hz - 1.0) > 1e-9:
            raise RuntimeError("physics timestep does not divide the control period")
        self.arm = ArmController(self.model, self.data, arm_cfg, control_dt=1.0 / self.control_hz)
        self.task.bind(self.model, self.data)
        self.images = bool(images)
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self._viewer = None
        self._renderers = Renderers(self.model)
        robot_bodies = {
            self.model.body(n).id
            for n in [f"link{i}" for i in range(1, 8)] + ["hand", "finger_l_body", "finger_r_body"]
        }
        self._robot_geoms = np.array(
            [g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in robot_bodies], dtype=int
        )
        self._robot_geom_mask = np.zeros(self.model.ngeom, bool)
        self._robot_geom_mask[self._robot_geoms] = True
        self._obst_mask = np.zeros(self.model.ngeom, bool)
        self._obst_mask[self.task.obstacle_geoms] = True
        if viewer:
            self.open_viewer()
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int) -> Observation:
        """Start a new episode; the same seed gives the same initial state."""
        self.seed = int(seed)
        q0 = self.draw_initial_state(self.seed, mujoco.mj_forward)
        # Let objects settle under gravity with the arm held still.
        self.arm.set_joints(q0, gripper=1.0)
        mujoco.mj_step(self.model, self.data, nstep=50)
        self.arm.set_joints(q0, gripper=1.0)
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.task.reset_state()
        self.ticks = 0
        self.collisions = 0  # arm-obstacle contact onsets
        self.collision_ticks = 0  # control ticks with an arm-obstacle contact
        self._in_contact = False
        self.collisions_by_body: dict[str, int] = {}  # contact onsets of each arm body
        #: (control tick of the episode, body) of each onset, the first MAX_ONSETS_LOGGED: the
        #: tick is the episode log's command row, which tells the chunk (and its source) that touched
        self.contact_onsets: list[tuple[int, str]] = []
        self._bodies_in_contact: set[str] = set()
        self._target = self.read_state().as_action()
        return self.observe()

    # ------------------------------------------------------------------ Robot interface
    @property
    def is_simulated(self) -> bool:
        return True

    def read_state(self) -> RobotState:
        return RobotState(
            ee_pos=self.arm.ee_pos(), ee_rot6d=self.arm.ee_rot6d(), ee_vel=self.arm.ee_vel(), gripper=self.arm.gripper()
        )

    def command(self, action: np.ndarray) -> None:
        a = check_action(action)
        self._target = a

    def advance(self) -> None:
        a = self._target
        self.arm.track(a[:3], rot6d_to_matrix(a[3:9]), float(a[9]))
        bodies: set[str] = set()
        for _ in range(self.physics_per_control):
            mujoco.mj_step(self.model, self.data)
            bodies |= self._robot_obstacle_contact()
        touching = bool(bodies)
        if touching:
            self.collision_ticks += 1
            if not self._in_contact:
                self.collisions += 1
        for b in sorted(bodies - self._bodies_in_contact):
            self.collisions_by_body[b] = self.collisions_by_body.get(b, 0) + 1
            if len(self.contact_onsets) < MAX_ONSETS_LOGGED:
                self.contact_onsets.append((self.ticks, b))
        self._in_contact, self._bodies_in_contact = touching, bodies
        self.ticks += 1
        self.task.update()
        if self._viewer is not None and self._viewer.is_running():
            self._viewer.sync()

    def _robot_obstacle_contact(self) -> set[str]:
        """The arm's bodies touching an obstacle now."""
        n = self.data.ncon
        if n == 0 or not self._obst_mask.any():
            return set()
        g1 = self.data.contact.geom1[:n]
        g2 = self.data.contact.geom2[:n]
        a = self._robot_geom_mask[g1] & self._obst_mask[g2]
        b = self._robot_geom_mask[g2] & self._obst_mask[g1]
        if not (a.any() or b.any()):
            return set()
        geoms = np.concatenate([g1[a], g2[b]])
        return {self.model.body(self.model.geom_bodyid[g]).name for g in geoms}

    def observe(self) -> Observation:
        st = self.read_state()
        low = np.concatenate([st.ee_pos, st.ee_rot6d, [st.gripper], self.task.task_obs()]).astype(np.float32)
        imgs = {}
        if self.images:
            for c in self.cameras:
                imgs[c] = self.render(c, self.image_size, self.image_size)
        return Observation(lowdim=low, images=imgs)

    # ------------------------------------------------------------------ rendering
    def render(
        self, camera: str = "ext0", width: int | None = None, height: int | None = None, shadows: bool | None = None
    ) -> np.ndarray:
        """RGB uint8 (H, W, 3) image from a named camera (offscreen).

        Shadows default to on only above 128 px: on a software GL they triple the cost of the
        small observation images.
        """
        width = width or self.image_size
        height = height or self.image_size
        if camera not in CAMERAS:
            raise ValueError(f"camera: unknown camera {camera!r} (known: {CAMERAS})")
        return self._renderers.render(self.data, camera, width, height, shadows)

    def open_viewer(self) -> bool:
        """Open a passive viewer when a display is available; returns whether one is open."""
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            return False
        import mujoco.viewer  # local import: needs a display

        self._viewer = mujoco.viewer.launch_passive(self.model, self.data)
        return True

    def close(self) -> None:
        self._renderers.close()
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None


def rendering_available() -> bool:
    """Whether offscreen rendering works in this process (tests skip image checks otherwise)."""
    ensure_gl_backend()
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom type='sphere' size='.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, 8, 8)
        r.update_scene(mujoco.MjData(m))
        r.render()
        r.close()
        return True
    except Exception:
        return False
