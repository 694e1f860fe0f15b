"""Cup transfer: carry a cup of "tea" (loose small spheres) to a coaster without spilling.

The cup is a 12-sided thin-walled shell (outer diameter about 6.4 cm, 8.6 cm tall) holding
``N_TEA`` spheres. A sphere leaving the cup is a spill and fails the episode at once.

Task observation: ``cup_pos(3), cup_rot6d(6), coaster_pos(3)`` (D_o = 22 with the EE prefix);
the cup origin is the centre of its base.
Success: the cup stands upright (tilt < 15 deg) on the coaster (centre within 3 cm), no sphere
has left it, and the gripper has let go.
"""

from __future__ import annotations

import numpy as np

from services.robot_sim.tasks.base import Task, footprint, sample_pair

N_WALLS = 12
WALL_R = 0.029  # radius of the wall mid-plane
WALL_HALF_T = 0.002
WALL_HALF_H = 0.04
BASE_H = 0.006
CUP_TOP = BASE_H + 2 * WALL_HALF_H
INNER_R = WALL_R - WALL_HALF_T
N_TEA = 10
TEA_R = 0.007
COASTER_R = 0.045
REGION_LO = (0.40, -0.22)
REGION_HI = (0.62, 0.22)


class CupTransfer(Task):
    name = "cup_transfer"
    time_limit = 25.0
    task_keys = [("cup_pos", 3), ("cup_rot6d", 6), ("coaster_pos", 3)]

    def objects_xml(self) -> str:
        half_w = np.pi * WALL_R / N_WALLS * 1.08  # slight overlap closes the seams
        walls = []
        for i in range(N_WALLS):
            th = 2 * np.pi * i / N_WALLS
            q = [np.cos(th / 2), 0, 0, np.sin(th / 2)]
            walls.append(
                f'<geom type="box" size="{WALL_HALF_T} {half_w:.5f} {WALL_HALF_H}" '
                f'pos="{WALL_R * np.cos(th):.5f} {WALL_R * np.sin(th):.5f} {BASE_H + WALL_HALF_H}" '
                f'quat="{q[0]:.6f} 0 0 {q[3]:.6f}" mass="0.008" rgba=".95 .95 .9 1" friction="1.5 0.02 0.002" condim="4"/>'
            )
        tea = []
        self._tea_local = []
        for i in range(N_TEA):
            layer, k = divmod(i, 5)
            th = 2 * np.pi * k / 5 + layer * np.pi / 5
            r = 0.0125
            tea.append(
                f'<body name="tea{i}" pos="0 0 0"><freejoint name="tea{i}"/>'
                f'<geom type="sphere" size="{TEA_R}" mass="0.003" rgba=".6 .35 .1 1" friction="0.6 0.01 0.001"/></body>'
            )
            self._tea_local.append(
                [r * np.cos(th), r * np.sin(th), BASE_H + TEA_R + 0.001 + layer * (2 * TEA_R + 0.002)]
            )
        return (
            '<body name="cup" pos="0.5 0 0"><freejoint name="cup"/>'
            f'<geom name="cup_base" type="cylinder" size="{WALL_R + WALL_HALF_T} {BASE_H / 2}" pos="0 0 {BASE_H / 2}" '
            'mass="0.03" rgba=".95 .95 .9 1"/>'
            + "".join(walls)
            + "</body>"
            + "".join(tea)
            + f'<body name="coaster" pos="0.5 0.2 0"><geom type="cylinder" size="{COASTER_R} 0.001" pos="0 0 0.001" '
            'rgba=".5 .3 .7 1" contype="0" conaffinity="0"/></body>'
        )

    def bind(self, model, data) -> None:
        super().bind(model, data)
        cup = model.body("cup").id
        self._cup_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == cup}
        self._finger_geoms = {
            model.geom(n).id for n in ("finger_l_pad", "finger_r_pad", "finger_l_bar", "finger_r_bar")
        }

    def reset_objects(self, rng: np.random.Generator) -> None:
        cup, coaster = sample_pair(rng, REGION_LO, REGION_HI, 0.22, 0.38)
        self.set_free("cup", [cup[0], cup[1], 0.0])
        for i, p in enumerate(self._tea_local):
            jitter = rng.uniform(-0.001, 0.001, size=3) * [1, 1, 0]
            self.set_free(f"tea{i}", np.array([cup[0], cup[1], 0.0]) + p + jitter)
        self.set_static("coaster", [coaster[0], coaster[1], 0.0])
        self.coaster_xy = coaster

    def reset_state(self) -> None:
        self._spilled = False

    def spilled_count(self) -> int:
        """Number of tea spheres outside the cup right now."""
        p, R = self.body_pose("cup")
        n = 0
        for i in range(N_TEA):
            q, _ = self.body_pose(f"tea{i}")
            loc = R.T @ (q - p)
            if np.hypot(loc[0], loc[1]) > INNER_R + 0.002 or loc[2] < -0.005 or loc[2] > CUP_TOP + 0.01:
                n += 1
        return n

    def update(self) -> None:
        if not self._spilled and self.spilled_count() > 0:
            self._spilled = True

    def failed(self) -> bool:
        return self._spilled

    def carry_path(self):
        p, _ = self.body_pose("cup")
        return p[:2].copy(), self.coaster_xy.copy()

    def keepout_points(self) -> np.ndarray:
        p, _ = self.body_pose("cup")
        return np.vstack([footprint(p, [0.032, 0.032]), footprint(self.coaster_xy, [0.035, 0.035])])

    def task_obs(self) -> np.ndarray:
        return np.concatenate([self.pose_obs("cup"), [self.coaster_xy[0], self.coaster_xy[1], 0.0]])

    def _touching(self) -> bool:
        for c in self.d.contact[: self.d.ncon]:
            if (c.geom1 in self._cup_geoms and c.geom2 in self._finger_geoms) or (
                c.geom2 in self._cup_geoms and c.geom1 in self._finger_geoms
            ):
                return True
        return False

    def success(self) -> bool:
        p, R = self.body_pose("cup")
        upright = R[2, 2] > np.cos(np.radians(15))
        on = np.linalg.norm(p[:2] - self.coaster_xy) < 0.03 and p[2] < 0.01
        return bool(upright and on and not self._spilled and self.spilled_count() == 0 and not self._touching())

    def expert_jobs(self) -> list:
        from services.robot_sim.expert import Job

        return [
            Job(
                body="cup",
                grasp_dz=0.062,
                place=np.array([self.coaster_xy[0], self.coaster_xy[1], 0.004]),
                sym=np.pi / 6,
                lift=(0.13, 0.17),
                pre_place=0.03,
                carry_speed=0.7,
                descend_speed=0.4,
                max_accel=0.6,
                arc=(0.02, 0.07),
            )
        ]
