"""PNG of the simulated world: scatterers by class, and each drive's GT and GNSS tracks."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from direg_core.sim.drives import SimDrive  # noqa: E402
from direg_core.sim.scene import Cls, World  # noqa: E402

_COLOURS = {
    Cls.POLE: "red",
    Cls.SIGN: "magenta",
    Cls.GUARDRAIL: "0.55",
    Cls.GUARDRAIL_POST: "0.3",
    Cls.FACADE: "saddlebrown",
    Cls.CORNER: "orange",
    Cls.KERB: "0.75",
    Cls.VEGETATION: "yellowgreen",
    Cls.TRUNK: "darkgreen",
}


def plot_world(
    world: World, drives: Sequence[SimDrive], path: str | Path, scan: tuple[int, int] | None = None
) -> Path:
    """Write the world map with tracks (and optionally one scan's detections) to ``path``.

    ``scan`` = (drive index, scan index) overlays that scan's detections under GT in black.
    """
    path = Path(path)
    fig, ax = plt.subplots(figsize=(16, 8), dpi=110)
    st = world.static
    for c, colour in _COLOURS.items():
        m = st.cls == int(c)
        if m.any():
            size = 4.0 if c in (Cls.POLE, Cls.SIGN, Cls.TRUNK) else 0.3
            ax.scatter(st.xy[m, 0], st.xy[m, 1], s=size, c=colour, lw=0, label=c.name.lower())
    if len(world.parking_xy):
        ax.scatter(
            world.parking_xy[:, 0],
            world.parking_xy[:, 1],
            s=0.5,
            c="cyan",
            lw=0,
            label="parking slot",
        )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, d in enumerate(drives):
        col = colours[i % len(colours)]
        ax.plot(d.base_gt[:, 0], d.base_gt[:, 1], "-", c=col, lw=0.8, label=f"{d.name} GT")
        ax.plot(d.base_coarse[:, 0], d.base_coarse[:, 1], ":", c=col, lw=0.8)
    if scan is not None:
        d = drives[scan[0]]
        sc = d.scans[scan[1]]
        T_gt = sc.T_map_from_sensor_gt
        assert T_gt is not None  # simulated scans carry their GT pose
        p = sc.points[:, :2] @ T_gt[:2, :2].T + T_gt[:2, 3]
        ax.scatter(p[:, 0], p[:, 1], s=3, c="k", lw=0, label=f"scan {d.name}#{scan[1]}")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"direg sim world (seed {world.seed}): {world.length / 1000:.1f} km of road, "
        f"{len(drives)} drives (solid GT, dotted GNSS)"
    )
    ax.legend(loc="upper left", fontsize=6, markerscale=4, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
