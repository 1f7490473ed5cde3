"""The frame layouts a motion tokenizer reads, by name: `as_layout("full" | "naive" | "human")`.

The robot's 137-d "full" and 35-d "naive" frames are `jaxschur.robot.representation`'s; the 69-d
"human" frame of Table I's human-motion ablation is `JointLayout` here (the pelvis's step and heading
change, then 22 joints in the heading frame; packed and unpacked by `tokenizer.human`).

The bottom of the tokenizer package: the frame sets (`data`), their on-disk cache (`shards`), the
metrics and the human route all name layouts through it, and it reads only `robot.representation`,
so none of them has to import another for a layout.
"""

from __future__ import annotations

import dataclasses

from jaxschur.robot.representation import LAYOUTS, FrameLayout

NUM_JOINTS = 22


@dataclasses.dataclass(frozen=True)
class JointLayout(FrameLayout):
    """Frames of the root's step and heading change (3) and J joint positions in the heading frame (J * 3)."""

    joints: int = NUM_JOINTS

    @property
    def dim(self) -> int:
        return 3 + 3 * self.joints

    @property
    def slices(self) -> dict[str, slice]:
        return {"root": slice(0, 3), "joints": slice(3, 3 + 3 * self.joints)}


HUMAN = JointLayout("human", keypoints=False)


def as_layout(layout) -> FrameLayout:
    """A `FrameLayout` from itself or its name ("full" | "naive" | "human")."""
    if isinstance(layout, FrameLayout):
        return layout
    if layout == "human":  # 22 human joints, the "trained on human motion" ablation
        return HUMAN
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown frame layout {layout!r}; choose from {sorted(LAYOUTS)}") from None
