"""Pick & place: grasp a 4 cm cube and put it on a target pad.

Task observation: ``cube_pos(3), cube_rot6d(6), pad_pos(3)`` (D_o = 22 with the EE prefix).
Success: the cube rests on the pad (centre within the pad radius in xy, at table height) and the
gripper has let go of it.
"""

from __future__ import annotations

import numpy as np

from services.robot_sim.tasks.base import Task, footprint, sample_pair, yaw_quat

CUBE_HALF = 0.02
PAD_RADIUS = 0.045
REGION_LO = (0.38, -0.24)
REGION_HI = (0.64, 0.24)


class PickPlace(Task):
    name = "pick_place"
    time_limit = 30.0  # keyboard-style demonstrations are slow (axis-aligned, with stops)
    task_keys = [("cube_pos", 3), ("cube_rot6d", 6), ("pad_pos", 3)]

    def objects_xml(self) -> str:
        h = CUBE_HALF
        return (
            f'<body name="cube" pos="0.5 0 {h}"><freejoint name="cube"/>'
            f'<geom name="cube" type="box" size="{h} {h} {h}" mass="0.08" rgba=".2 .5 .9 1" '
            'friction="1.5 0.02 0.002" condim="4"/></body>'
            f'<body name="pad" pos="0.5 0.2 0"><geom name="pad" type="cylinder" size="{PAD_RADIUS} 0.001" '
            'pos="0 0 0.001" rgba=".2 .8 .3 1" contype="0" conaffinity="0"/></body>'
        )

    def reset_objects(self, rng: np.random.Generator) -> None:
        cube, pad = sample_pair(rng, REGION_LO, REGION_HI, 0.22, 0.40)
        self.cube_yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
        self.set_free("cube", [cube[0], cube[1], CUBE_HALF], yaw_quat(self.cube_yaw))
        self.set_static("pad", [pad[0], pad[1], 0.0])
        self.pad_xy = pad

    def carry_path(self):
        p, _ = self.body_pose("cube")
        return p[:2].copy(), self.pad_xy.copy()

    def keepout_points(self) -> np.ndarray:
        p, _ = self.body_pose("cube")
        return np.vstack([footprint(p, [CUBE_HALF, CUBE_HALF], self.cube_yaw), footprint(self.pad_xy, [0.03, 0.03])])

    def task_obs(self) -> np.ndarray:
        pad = np.array([self.pad_xy[0], self.pad_xy[1], 0.0])
        return np.concatenate([self.pose_obs("cube"), pad])

    def cube_touching_fingers(self) -> bool:
        cube = self.m.geom("cube").id
        fingers = {self.m.geom(n).id for n in ("finger_l_pad", "finger_r_pad", "finger_l_bar", "finger_r_bar")}
        for c in self.d.contact[: self.d.ncon]:
            if (c.geom1 == cube and c.geom2 in fingers) or (c.geom2 == cube and c.geom1 in fingers):
                return True
        return False

    def success(self) -> bool:
        p, R = self.body_pose("cube")
        on_pad = np.linalg.norm(p[:2] - self.pad_xy) < PAD_RADIUS and p[2] < CUBE_HALF + 0.01
        return bool(on_pad and not self.cube_touching_fingers())

    def expert_jobs(self) -> list:
        from services.robot_sim.expert import Job

        return [Job(body="cube", grasp_dz=0.004, place=np.array([self.pad_xy[0], self.pad_xy[1], CUBE_HALF + 0.006]))]
