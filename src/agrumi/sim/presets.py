"""Simulator presets: what differs between a quick test session and the paper's."""

from __future__ import annotations

from dataclasses import dataclass, replace

#: external cameras the simulator knows how to place (scene.MAX_EXTERNAL)
MAX_EXTERNAL = 4
#: the on-board heights --onboard-size accepts: below 240 the finger markers
#: are a few pixels; above 1520 (the GoPro's 2.7K 4:3) the renderer is slow
#: for nothing a real recording would have
MIN_ONBOARD_HEIGHT, MAX_ONBOARD_HEIGHT = 240, 1520


@dataclass(frozen=True)
class Preset:
    name: str
    n_tasks: int
    onboard_size: tuple[int, int]  # (width, height)
    onboard_fps: float
    external_size: tuple[int, int]
    external_fps: float
    n_external: int = 2
    #: seconds of each "all external cameras blind" window and its period (0: none)
    blackout_s: float = 0.0
    blackout_period_s: float = 0.0
    #: a factor on how long each motion phase lasts (1 = the paper's pace)
    pace: float = 1.0
    #: fraction of on-board frames in which finger markers are unreadable (mud,
    #: glare): one or both of them
    finger_dropout: float = 0.0
    #: a leaf sways in front of the storage marker and hides part of it at times
    storage_occluded: bool = False
    #: each external camera's distance to the workspace centre is drawn in this
    #: range (m); beyond what the ~85 deg lens resolves, the lens is longer (scene.lens_zoom)
    external_distance_m: tuple[float, float] = (1.2, 4.0)
    #: wind speed at the canopy (m/s): a layer of leaves in front of the wall
    #: sway in it (wind.py; 3 is a gentle breeze). 0: no such leaves, a still scene
    wind: float = 0.0
    #: the wall's foliage is one 0.5 m tile repeated (scene.FOLIAGE_TILE_PX),
    #: as a real row looks alike everywhere, instead of one 4 x 3 m texture
    repeating_foliage: bool = False
    #: no external camera is recorded: the session UMI itself records (the
    #: GoPro alone), for segment and for ORB-SLAM3 against the ground truth.
    #: The scene is still drawn with its cameras, so the seed's layout, motion,
    #: light and on-board videos are those of the session with them
    onboard_only: bool = False


PRESETS: dict[str, Preset] = {
    # About 15 s with 2 apples at small resolutions: what the tests render.
    "quick": Preset("quick", 2, (480, 360), 60.0, (800, 450), 30.0, pace=0.9),
    # The paper's experiment: 3 apples; on-board 960x720 at 60 fps (UMI's SLAM
    # resolution), externals 1280x720 at 30 fps.
    "paper": Preset("paper", 3, (960, 720), 60.0, (1280, 720), 30.0),
    # The paper's session with every external camera blind for 1 s in every 5 s
    # (something in front of the lenses): what the fusion must bridge.
    "occlusion": Preset("occlusion", 3, (960, 720), 60.0, (1280, 720), 30.0, blackout_s=1.0, blackout_period_s=5.0),
}


def get_preset(
    name: str,
    n_tasks: int | None = None,
    n_external: int | None = None,
    finger_dropout: float | None = None,
    storage_occluded: bool | None = None,
    wind: float | None = None,
    repeating_foliage: bool | None = None,
    onboard_size: tuple[int, int] | None = None,
    onboard_only: bool | None = None,
) -> Preset:
    from ..errors import InputError

    if name not in PRESETS:
        raise InputError(f"unknown preset '{name}', expected one of {sorted(PRESETS)}")
    p = PRESETS[name]
    if n_tasks is not None:
        if n_tasks < 1:
            raise InputError(f"--tasks must be at least 1, got {n_tasks}")
        p = replace(p, n_tasks=n_tasks)
    if n_external is not None:
        if not 2 <= n_external <= MAX_EXTERNAL:
            raise InputError(f"--cameras must be 2 to {MAX_EXTERNAL} (each camera must see another's tag), got {n_external}")
        p = replace(p, n_external=n_external)
    if finger_dropout is not None:
        if not 0 <= finger_dropout < 1:
            raise InputError(f"--finger-dropout must be in [0, 1), got {finger_dropout}")
        p = replace(p, finger_dropout=finger_dropout)
    if storage_occluded is not None:
        p = replace(p, storage_occluded=storage_occluded)
    if wind is not None:
        from .wind import MAX_WIND_M_S

        if not 0 <= wind <= MAX_WIND_M_S:  # NaN fails too
            raise InputError(f"--wind must be a wind speed from 0 to {MAX_WIND_M_S:g} m/s, got {wind:g}")
        p = replace(p, wind=float(wind))
    if repeating_foliage is not None:
        p = replace(p, repeating_foliage=repeating_foliage)
    if onboard_size is not None:
        w, h = onboard_size
        # H.264 in 4:2:0 needs even sides; the lens is scaled by the height and
        # cropped or padded sideways (camera.FisheyeCamera.scaled), as UMI does
        if not (MIN_ONBOARD_HEIGHT <= h <= MAX_ONBOARD_HEIGHT and h <= w <= 2 * h and w % 2 == 0 and h % 2 == 0):
            raise InputError(f"--onboard-size must be WIDTHxHEIGHT, both even, the height {MIN_ONBOARD_HEIGHT} to "
                             f"{MAX_ONBOARD_HEIGHT} and the width 1 to 2 times it (960x720 is UMI's SLAM size), got {w}x{h}")
        p = replace(p, onboard_size=(int(w), int(h)))
    if onboard_only is not None:
        p = replace(p, onboard_only=onboard_only)
    return p


def parse_size(text: str) -> tuple[int, int]:
    """'960x720' -> (960, 720); anything else is an InputError naming what was expected."""
    from ..errors import InputError

    parts = text.lower().split("x")
    if len(parts) != 2 or not all(q.strip().isdigit() for q in parts):
        raise InputError(f"--onboard-size must be WIDTHxHEIGHT in pixels, e.g. 960x720, got '{text}'")
    return int(parts[0]), int(parts[1])
