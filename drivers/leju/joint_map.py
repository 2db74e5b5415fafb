"""The hardware node's joint order against the robot description's, matched by name in this one place.

The node orders its 28 joints as ``getMotorNames()`` returns them (leju_sdk.md §1, identical for
versions 42, 45 and 46). It names the head motors by their link (``zhead_1_link``), the others by
their joint: a vendor name is matched to the description's joint of that name, or else to the joint
whose child link it is. The description stays the source of truth; this table only says where each
of its joints sits in the vendor's arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.robot import ROBOT, RobotDescription

VENDOR_JOINT_ORDER: tuple[str, ...] = (
    *(f"leg_l{i}_joint" for i in range(1, 7)), *(f"leg_r{i}_joint" for i in range(1, 7)),
    *(f"zarm_l{i}_joint" for i in range(1, 8)), *(f"zarm_r{i}_joint" for i in range(1, 8)),
    "zhead_1_link", "zhead_2_link",
)


@dataclass(frozen=True)
class VendorJointMap:
    """``to_vendor[k]`` is the description index of vendor slot k; ``from_vendor[i]`` the vendor slot of joint i."""

    to_vendor: np.ndarray
    from_vendor: np.ndarray

    @classmethod
    def build(cls, robot: RobotDescription = ROBOT, vendor_order: tuple[str, ...] = VENDOR_JOINT_ORDER) -> "VendorJointMap":
        """Match by name; ValueError naming the joint when a name is missing on either side or repeated."""
        by_name = {j.name: i for i, j in enumerate(robot.joints)}
        by_link = {j.child: i for i, j in enumerate(robot.joints)}
        to_vendor = []
        for name in vendor_order:
            i = by_name.get(name, by_link.get(name))
            if i is None:
                raise ValueError(f"the hardware node's joint {name!r} is not in the robot description {robot.name!r}")
            to_vendor.append(i)
        if len(set(to_vendor)) != len(to_vendor):
            raise ValueError("the hardware node's joint order names a description joint twice")
        missing = [robot.joint_names[i] for i in range(robot.num_joints) if i not in set(to_vendor)]
        if missing:
            raise ValueError(f"the hardware node's joint order lacks {', '.join(missing)}")
        to = np.array(to_vendor, dtype=np.int64)
        frm = np.empty_like(to)
        frm[to] = np.arange(len(to))
        return cls(to, frm)

    @property
    def size(self) -> int:
        return len(self.to_vendor)

    def to_vendor_order(self, values: np.ndarray) -> np.ndarray:
        """Description order -> vendor order."""
        return np.asarray(values)[self.to_vendor]

    def to_robot_order(self, values, what: str) -> np.ndarray:
        """Vendor order -> description order; ValueError when the array has the wrong length."""
        a = np.asarray(values, dtype=float)
        if a.shape != (self.size,):
            raise ValueError(f"{what} has {a.size} entries, expected {self.size}")
        return a[self.from_vendor]
