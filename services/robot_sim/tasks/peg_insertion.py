"""Peg insertion: grasp an upright round peg and insert it into a square socket hole.

Peg: cylinder of radius 12 mm, 8 cm long, standing on the table. Socket: a 8 x 8 x 4 cm block
with a square through-hole of 27 mm side, so the diametral clearance is 3 mm (<= 4 mm).

Task observation: ``peg_pos(3), peg_rot6d(6), hole_pos(3)`` (D_o = 22 with the EE prefix);
the peg origin is its centre, the hole position is the centre of the hole at table height.
Success: the peg's axis is inside the hole and its bottom is at least 2 cm below the socket top.
"""

from __future__ import annotations

import numpy as np

from services.robot_sim.tasks.base import Task, footprint, sample_pair

PEG_R = 0.012
PEG_HALF = 0.04
HOLE_HALF = 0.0135
SOCKET_HALF = 0.04
SOCKET_H = 0.04
REGION_LO = (0.40, -0.22)
REGION_HI = (0.62, 0.22)


class PegInsertion(Task):
    name = "peg_insertion"
    time_limit = 25.0
    task_keys = [("peg_pos", 3), ("peg_rot6d", 6), ("hole_pos", 3)]

    def objects_xml(self) -> str:
        w = (SOCKET_HALF - HOLE_HALF) / 2  # half thickness of a wall
        c = HOLE_HALF + w
        hz = SOCKET_H / 2
        col = 'rgba=".55 .55 .6 1" friction="0.6 0.01 0.001"'
        walls = (
            f'<geom type="box" size="{SOCKET_HALF} {w} {hz}" pos="0 {c} {hz}" {col}/>'
            f'<geom type="box" size="{SOCKET_HALF} {w} {hz}" pos="0 {-c} {hz}" {col}/>'
            f'<geom type="box" size="{w} {HOLE_HALF} {hz}" pos="{c} 0 {hz}" {col}/>'
            f'<geom type="box" size="{w} {HOLE_HALF} {hz}" pos="{-c} 0 {hz}" {col}/>'
        )
        return (
            f'<body name="peg" pos="0.5 0 {PEG_HALF}"><freejoint name="peg"/>'
            f'<geom name="peg" type="cylinder" size="{PEG_R} {PEG_HALF}" mass="0.05" rgba=".9 .6 .1 1" '
            'friction="1.5 0.02 0.002" condim="4"/></body>'
            f'<body name="socket" pos="0.5 0.2 0">{walls}</body>'
        )

    def reset_objects(self, rng: np.random.Generator) -> None:
        peg, hole = sample_pair(rng, REGION_LO, REGION_HI, 0.22, 0.38)
        self.set_free("peg", [peg[0], peg[1], PEG_HALF])
        self.set_static("socket", [hole[0], hole[1], 0.0])
        self.hole_xy = hole

    def carry_path(self):
        p, _ = self.body_pose("peg")
        return p[:2].copy(), self.hole_xy.copy()

    def keepout_points(self) -> np.ndarray:
        p, _ = self.body_pose("peg")
        return np.vstack([footprint(p, [PEG_R, PEG_R]), footprint(self.hole_xy, [SOCKET_HALF, SOCKET_HALF])])

    def task_obs(self) -> np.ndarray:
        return np.concatenate([self.pose_obs("peg"), [self.hole_xy[0], self.hole_xy[1], 0.0]])

    def success(self) -> bool:
        p, R = self.body_pose("peg")
        bottom = p - PEG_HALF * R[:, 2]
        inside = np.all(np.abs(bottom[:2] - self.hole_xy) < HOLE_HALF) and np.all(
            np.abs(p[:2] - self.hole_xy) < HOLE_HALF
        )
        return bool(inside and bottom[2] < SOCKET_H - 0.02)

    def expert_jobs(self) -> list:
        from services.robot_sim.expert import Job

        return [
            Job(
                body="peg",
                grasp_dz=0.025,
                place=np.array([self.hole_xy[0], self.hole_xy[1], PEG_HALF + 0.002]),
                sym=None,
                lift=(0.13, 0.17),
                pre_place=0.05,
                descend_speed=0.35,
                contact_above_place=SOCKET_H - 0.002,  # the peg's bottom at the socket's top
            )
        ]
