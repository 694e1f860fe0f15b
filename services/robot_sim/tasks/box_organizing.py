"""Box organizing: put two boxes into a tray, in a given order (red first, then blue).

The tray (24 x 14 cm inside, 3 cm walls) has two slots along its long axis; the red box goes to
slot 1, the blue box to slot 2. The order is fixed: the red box must enter the tray first.

Task observation: ``red_pos(3), red_rot6d(6), blue_pos(3), blue_rot6d(6), slot1_pos(3),
slot2_pos(3)`` (D_o = 34 with the EE prefix); slot positions are at table height.
Success: both boxes lie inside the tray, the red one entered first, and the gripper has let go.
"""

from __future__ import annotations

import numpy as np

from services.robot_sim.tasks.base import Task, footprint, sample_xy, yaw_quat

BOX_HALF = 0.02
TRAY_IN = (0.07, 0.12)  # inner half extents (x, y); the long axis is the tray's y axis
TRAY_WALL_T = 0.005
TRAY_WALL_H = 0.03
TRAY_BASE = 0.005
SLOT_OFFSET = 0.055
REGION_LO = (0.38, -0.26)
REGION_HI = (0.64, 0.26)


class BoxOrganizing(Task):
    name = "box_organizing"
    time_limit = 40.0
    task_keys = [
        ("red_pos", 3),
        ("red_rot6d", 6),
        ("blue_pos", 3),
        ("blue_rot6d", 6),
        ("slot1_pos", 3),
        ("slot2_pos", 3),
    ]

    def objects_xml(self) -> str:
        h = BOX_HALF
        ix, iy = TRAY_IN
        t, wh = TRAY_WALL_T, TRAY_WALL_H / 2
        col = 'rgba=".75 .7 .55 1"'
        tray = (
            f'<geom type="box" size="{ix + 2 * t} {iy + 2 * t} {TRAY_BASE / 2}" pos="0 0 {TRAY_BASE / 2}" {col}/>'
            f'<geom type="box" size="{ix + 2 * t} {t} {wh}" pos="0 {iy + t} {TRAY_BASE + wh}" {col}/>'
            f'<geom type="box" size="{ix + 2 * t} {t} {wh}" pos="0 {-(iy + t)} {TRAY_BASE + wh}" {col}/>'
            f'<geom type="box" size="{t} {iy} {wh}" pos="{ix + t} 0 {TRAY_BASE + wh}" {col}/>'
            f'<geom type="box" size="{t} {iy} {wh}" pos="{-(ix + t)} 0 {TRAY_BASE + wh}" {col}/>'
        )
        boxes = ""
        for name, rgba in (("red", ".9 .2 .2 1"), ("blue", ".2 .4 .9 1")):
            boxes += (
                f'<body name="{name}" pos="0.5 0 {h}"><freejoint name="{name}"/>'
                f'<geom name="{name}" type="box" size="{h} {h} {h}" mass="0.08" rgba="{rgba}" '
                'friction="1.5 0.02 0.002" condim="4"/></body>'
            )
        return boxes + f'<body name="tray" pos="0.5 0.2 0">{tray}</body>'

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._box_geoms = {model.geom("red").id, model.geom("blue").id}
        self._finger_geoms = {
            model.geom(n).id for n in ("finger_l_pad", "finger_r_pad", "finger_l_bar", "finger_r_bar")
        }

    def reset_objects(self, rng: np.random.Generator) -> None:
        for _ in range(500):
            tray = sample_xy(rng, (0.46, -0.17), (0.58, 0.17))
            tray_yaw = float(rng.uniform(-0.3, 0.3))
            red, blue = sample_xy(rng, REGION_LO, REGION_HI), sample_xy(rng, REGION_LO, REGION_HI)
            # Boxes clear of the tray (in its frame) and of each other.
            c, s = np.cos(tray_yaw), np.sin(tray_yaw)
            Rt = np.array([[c, s], [-s, c]])
            ok = all(np.any(np.abs(Rt @ (b - tray)) > np.array(TRAY_IN) + 0.09) for b in (red, blue))
            mid = (red + blue) / 2
            if ok and np.linalg.norm(red - blue) > 0.09 and np.linalg.norm(mid - tray) > 0.24:
                break
        self.tray_xy, self.tray_yaw = tray, tray_yaw
        self.yaws = {
            "red": float(rng.uniform(-np.pi / 4, np.pi / 4)),
            "blue": float(rng.uniform(-np.pi / 4, np.pi / 4)),
        }
        self.set_free("red", [red[0], red[1], BOX_HALF], yaw_quat(self.yaws["red"]))
        self.set_free("blue", [blue[0], blue[1], BOX_HALF], yaw_quat(self.yaws["blue"]))
        self.set_static("tray", [tray[0], tray[1], 0.0], yaw_quat(tray_yaw))

    def slots(self) -> tuple[np.ndarray, np.ndarray]:
        axis = np.array([-np.sin(self.tray_yaw), np.cos(self.tray_yaw)])  # tray y axis in the world
        s1 = self.tray_xy - SLOT_OFFSET * axis
        s2 = self.tray_xy + SLOT_OFFSET * axis
        return np.array([s1[0], s1[1], 0.0]), np.array([s2[0], s2[1], 0.0])

    def reset_state(self) -> None:
        self._entered: dict[str, int] = {}
        self._tick = 0

    def in_tray(self, name: str) -> bool:
        p, _ = self.body_pose(name)
        c, s = np.cos(self.tray_yaw), np.sin(self.tray_yaw)
        loc = np.array([[c, s], [-s, c]]) @ (p[:2] - self.tray_xy)
        return bool(np.all(np.abs(loc) < np.array(TRAY_IN)) and p[2] < TRAY_BASE + TRAY_WALL_H + 0.01)

    def update(self) -> None:
        self._tick += 1
        for n in ("red", "blue"):
            if n not in self._entered and self.in_tray(n):
                self._entered[n] = self._tick

    def failed(self) -> bool:
        # Blue in the tray before red breaks the order for good.
        return "blue" in self._entered and self._entered.get("red", 10**9) > self._entered["blue"]

    def carry_path(self):
        a, _ = self.body_pose("red")
        b, _ = self.body_pose("blue")
        return ((a[:2] + b[:2]) / 2).copy(), self.tray_xy.copy()

    def keepout_points(self) -> np.ndarray:
        pts = [footprint(self.tray_xy, np.array(TRAY_IN) + 0.01, self.tray_yaw)]
        for n in ("red", "blue"):
            p, _ = self.body_pose(n)
            pts.append(footprint(p, [BOX_HALF, BOX_HALF], self.yaws[n]))
        return np.vstack(pts)

    def task_obs(self) -> np.ndarray:
        s1, s2 = self.slots()
        return np.concatenate([self.pose_obs("red"), self.pose_obs("blue"), s1, s2])

    def _touching(self) -> bool:
        for c in self.d.contact[: self.d.ncon]:
            if (c.geom1 in self._box_geoms and c.geom2 in self._finger_geoms) or (
                c.geom2 in self._box_geoms and c.geom1 in self._finger_geoms
            ):
                return True
        return False

    def success(self) -> bool:
        both = self.in_tray("red") and self.in_tray("blue")
        order = "red" in self._entered and "blue" in self._entered and self._entered["red"] <= self._entered["blue"]
        return bool(both and order and not self._touching())

    def expert_jobs(self) -> list:
        from services.robot_sim.expert import Job

        s1, s2 = self.slots()
        z = TRAY_BASE + BOX_HALF + 0.006
        return [
            Job(body="red", grasp_dz=0.004, place=np.array([s1[0], s1[1], z])),
            Job(body="blue", grasp_dz=0.004, place=np.array([s2[0], s2[1], z])),
        ]
