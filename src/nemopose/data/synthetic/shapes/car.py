"""Cars: sedan, hatchback, suv (roof rails, spare wheel), pickup (open bed), van (panel
sides). Natural units: metres; the front (headlights) at -Y, Z up.

A car is built along stations ``t`` that run from 0 (front) to 1 (rear): a lower body of
rounded-box sections, a trapezoid cabin whose slopes are the glass, wheels, lights and
bumpers, and the subtype's extras (a pickup's bed, an SUV's rails and spare wheel).
"""

from __future__ import annotations

import numpy as np

from .primitives import Parts, ShapeFamily, beam, box, cylinder, loft, superellipse

CAR_PARTS = ("body", "window", "tyre", "rim", "headlight", "taillight", "bumper", "grille")
#: The car's keypoints (PASCAL3D+'s names where they mean the same point; "left" is the
#: car's own left, CAD +X): wheel centres (the rims' outer faces), the roof corners above
#: the windshield and the rear window, the headlights' and taillights' outer faces.
CAR_KEYPOINTS = (
    "left_front_wheel", "left_back_wheel", "right_front_wheel", "right_back_wheel",
    "upper_left_windshield", "upper_right_windshield", "upper_left_rearwindow", "upper_right_rearwindow",
    "left_front_light", "right_front_light", "left_back_light", "right_back_light",
)  # fmt: skip


def _car(p: dict) -> Parts:
    """Car from a parameter dict (see the ``_CAR_*`` tables); stations ``t`` run 0 (front) .. 1 (rear)."""
    P = Parts(CAR_PARTS)
    _lower_body(P, p)
    _cabin(P, p)
    _wheels(P, p)
    _lights_and_bumpers(P, p)
    if p["bed"]:
        _pickup_bed(P, p)
    if p["rails"]:
        _roof_rails(P, p)
    if p["spare"]:
        _spare_wheel(P, p)
    _keypoints(P, p)
    return P


def _keypoints(P: Parts, p: dict) -> None:
    """:data:`CAR_KEYPOINTS` on the surfaces the other builders made."""
    L, W = p["length"], p["width"]
    rim_out = W / 2 + 0.02 + 0.012  # the outer face of the rim disc (see _wheels)
    for side, axle in (("front", "axle_f"), ("back", "axle_r")):
        y = _y_at(p, p[axle])
        P.keypoint_pair(f"left_{side}_wheel", f"right_{side}_wheel", lambda s: (s * rim_out, y, p["wheel_r"]))
    ht = p["cab_hw_top"] * W / 2  # the cabin's roof corners (see _cabin)
    for glass, station in (("windshield", "cab_b"), ("rearwindow", "cab_c")):
        y = _y_at(p, p[station])
        P.keypoint_pair(f"upper_left_{glass}", f"upper_right_{glass}", lambda s: (s * ht, y, p["roof"]))
    yf, yr = -L / 2, L / 2  # the lights' outer faces (see _lights_and_bumpers)
    P.keypoint_pair("left_front_light", "right_front_light", lambda s: (s * 0.33 * W, yf - 0.01, p["hood"] - 0.11))
    P.keypoint_pair("left_back_light", "right_back_light", lambda s: (s * 0.38 * W, yr + 0.02, p["deck"] - 0.14))


def _y_at(p: dict, t: float) -> float:
    """Y of station ``t`` (0: front, 1: rear)."""
    L = p["length"]
    return -L / 2 + t * L


def _lower_body(P: Parts, p: dict) -> None:
    """The body below the beltline: rounded-box sections lofted along Y."""
    W = p["width"]
    zb, hood, belt, deck = p["z_bottom"], p["hood"], p["belt"], p["deck"]
    ca, cd = p["cab_a"], p["cab_d"]
    prof = [(0.0, hood - 0.18, zb + 0.08, 0.90), (0.025, hood - 0.05, zb + 0.02, 0.97), (0.08, hood, zb, 1.0)]
    prof.append((ca, belt, zb, 1.0))
    if p["step"]:  # pickup: the body stays at the beltline under the cab, then drops to the bed floor
        prof += [(cd, belt, zb, 1.0), (cd + 0.012, deck, zb, 1.0)]
    else:
        prof.append((min(cd, 0.94), deck, zb, 1.0))
    prof += [(0.975, deck - 0.03, zb + 0.02, 0.98), (1.0, deck - 0.15, zb + 0.10, 0.9)]
    ring = superellipse(1.0, 1.0, 4.0, 20)
    rings = []
    for t, top, bot, hw in prof:
        z = (top + bot) / 2 + ring[:, 1] * (top - bot) / 2
        rings.append(np.c_[ring[:, 0] * hw * W / 2, np.full(len(ring), _y_at(p, t)), z])
    P.add("body", loft(np.stack(rings)))


def _cabin(P: Parts, p: dict) -> None:
    """The cabin (greenhouse): trapezoid sections at stations ``cab_a .. cab_d``, glass on
    the windshield and rear slopes and on the sides (but for a van's panel sides), and a
    B-pillar splitting the side glass."""
    W = p["width"]
    belt, deck, roof = p["belt"], p["deck"], p["roof"]
    ca, cb, cc, cd = p["cab_a"], p["cab_b"], p["cab_c"], p["cab_d"]
    hb, ht = p["cab_hw_bottom"] * W / 2, p["cab_hw_top"] * W / 2
    crown = 0.03
    cab_top = [belt + 0.04, roof, roof, (belt if p["step"] else deck) + 0.04]
    cab_bot = [belt - 0.08, belt - 0.08, belt - 0.08, (belt if p["step"] else deck) - 0.08]
    rings = []
    for t, z1, z0 in zip((ca, cb, cc, cd), cab_top, cab_bot):
        zm = 0.5 * (z0 + z1)
        pts = [
            (hb, z0),
            (0.5 * (hb + ht), zm),
            (ht, z1),
            (0.35 * ht, z1 + crown),
            (-0.35 * ht, z1 + crown),
            (-ht, z1),
            (-0.5 * (hb + ht), zm),
            (-hb, z0),
        ]
        rings.append(np.array([(x, _y_at(p, t), z) for x, z in pts]))
    cab = loft(np.stack(rings))
    P.add(None, cab, _cabin_face_parts(cab, p))
    if p["pillar"]:  # B-pillar splits the side glass
        t = 0.5 * (cb + cc)
        P.add_mirrored(
            "body",
            lambda s: box(
                [s * 0.5 * (hb + ht) * 1.01, _y_at(p, t), 0.5 * (belt + roof)],
                [0.5 * (hb - ht) + 0.03, 0.04, 0.5 * (roof - belt)],
            ),
        )


def _cabin_face_parts(cab, p: dict) -> list[str]:
    """Part name of each face of the cabin loft: window or body (roof, panels, bottom)."""
    stations = (p["cab_a"], p["cab_b"], p["cab_c"], p["cab_d"])
    panel_from = p["panel_from"]
    names = []
    for st, rg in zip(cab.station, cab.ring):
        if rg in (2, 3, 4) and 0 <= st <= 2:  # top strip: glass on the slopes, roof in between
            names.append("body" if st == 1 else "window")
        elif rg in (0, 1, 5, 6) and 0 <= st <= 2:  # sides
            t_mid = stations[st] * 0.5 + stations[st + 1] * 0.5
            names.append("body" if t_mid > panel_from else "window")
        elif rg == 7:  # bottom, hidden in the body
            names.append("body")
        else:
            names.append("window")
    return names


def _wheels(P: Parts, p: dict) -> None:
    """Four wheels: a tyre and a rim disc on its outside."""
    W = p["width"]
    r, w = p["wheel_r"], p["wheel_w"]
    for t in (p["axle_f"], p["axle_r"]):
        y = _y_at(p, t)
        for s in (1.0, -1.0):
            x_out = s * (W / 2 + 0.02)
            x_in = s * (W / 2 + 0.02 - w)
            P.add("tyre", cylinder([x_in, y, r], [x_out, y, r], r, K=16))
            P.add("rim", cylinder([x_out - s * 0.01, y, r], [x_out + s * 0.012, y, r], 0.62 * r, K=12))


def _lights_and_bumpers(P: Parts, p: dict) -> None:
    """Front: headlights, grille, bumper; rear: bumper, taillights."""
    L, W = p["length"], p["width"]
    zb, hood, deck = p["z_bottom"], p["hood"], p["deck"]
    yf, yr = -L / 2, L / 2
    hl_w = p["light_w"]
    P.add_mirrored("headlight", lambda s: box([s * 0.33 * W, yf + 0.06, hood - 0.11], [hl_w, 0.07, 0.055], bevel=0.02))
    P.add(
        "grille",
        box([0.0, yf + 0.03, 0.5 * (hood - 0.2 + zb + 0.22)], [0.2 * W, 0.045, 0.5 * (hood - 0.2 - zb - 0.22)]),
    )
    P.add("bumper", box([0.0, yf + 0.02, zb + 0.13], [0.47 * W, 0.06, 0.09], bevel=0.03))
    P.add("bumper", box([0.0, yr - 0.02, zb + 0.15], [0.47 * W, 0.06, 0.09], bevel=0.03))
    tl_z = deck - 0.14
    P.add_mirrored("taillight", lambda s: box([s * 0.38 * W, yr - 0.05, tl_z], [0.12, 0.07, 0.07], bevel=0.02))


def _pickup_bed(P: Parts, p: dict) -> None:
    """A pickup's bed: side walls and the tailgate."""
    W = p["width"]
    belt, deck = p["belt"], p["deck"]
    y0, y1 = _y_at(p, p["cab_d"] + 0.02), _y_at(p, 1.0) - 0.03
    top = belt + 0.02
    P.add_mirrored(
        "body",
        lambda s: box(
            [s * 0.47 * W, 0.5 * (y0 + y1), 0.5 * (deck + top)], [0.035, 0.5 * (y1 - y0), 0.5 * (top - deck) + 0.03]
        ),
    )
    P.add("body", box([0.0, y1 - 0.03, 0.5 * (deck + top)], [0.47 * W, 0.035, 0.5 * (top - deck) + 0.03]))


def _roof_rails(P: Parts, p: dict) -> None:
    """An SUV's roof rails."""
    ht = p["cab_hw_top"] * p["width"] / 2
    roof = p["roof"]
    y0, y1 = _y_at(p, p["cab_b"] + 0.03), _y_at(p, p["cab_c"] - 0.02)
    for s in (1.0, -1.0):
        x = s * 0.8 * ht
        P.add("bumper", beam([x, y0, roof + 0.02], [x, y1, roof + 0.02], 0.025, 0.045, up=(0, 0, 1)))


def _spare_wheel(P: Parts, p: dict) -> None:
    """An SUV's spare wheel on the tailgate."""
    r, yr = p["wheel_r"], p["length"] / 2
    zs = 0.5 * (p["deck"] + p["z_bottom"]) + 0.2
    P.add("tyre", cylinder([0.0, yr - 0.05, zs], [0.0, yr + 0.2, zs], 0.85 * r, K=16))
    P.add("rim", cylinder([0.0, yr + 0.18, zs], [0.0, yr + 0.215, zs], 0.5 * r, K=12))


def _car_fix(p: dict) -> dict:
    """Keep sampled car parameters consistent (station order, heights)."""
    p["cab_a"] = min(max(p["cab_a"], 0.1), 0.6)
    p["cab_b"] = max(p["cab_b"], p["cab_a"] + 0.04)
    p["cab_c"] = max(p["cab_c"], p["cab_b"] + 0.08)
    p["cab_d"] = min(max(p["cab_d"], p["cab_c"] + 0.02), 0.97)
    p["belt"] = max(p["belt"], p["z_bottom"] + 0.35)
    p["hood"] = min(p["hood"], p["belt"] + 0.05)
    p["deck"] = min(max(p["deck"], p["z_bottom"] + 0.3), p["roof"] - 0.25)
    p["roof"] = max(p["roof"], p["belt"] + 0.3)
    p["wheel_r"] = min(p["wheel_r"], 0.5 * (p["belt"] + p["z_bottom"]))
    p["cab_hw_top"] = min(p["cab_hw_top"], p["cab_hw_bottom"] - 0.04)
    return p


_CAR_COMMON = dict(
    length=(4.7, 0.12),
    width=(1.8, 0.08),
    z_bottom=(0.25, 0.15),
    wheel_r=(0.33, 0.10),
    wheel_w=(0.22, 0.15),
    axle_f=(0.17, 0.10),
    axle_r=(0.80, 0.04),
    cab_hw_bottom=(0.92, 0.04),
    cab_hw_top=(0.74, 0.08),
    light_w=(0.15, 0.2),
)


def _car_params(**over) -> dict:
    d = dict(_CAR_COMMON)
    d.update(over)
    d.setdefault("step", (0, 0))
    d.setdefault("bed", (0, 0))
    d.setdefault("spare", (0, 0))
    d.setdefault("pillar", (1, 0))
    d.setdefault("rails", (0, 0))
    d.setdefault("panel_from", (2.0, 0))
    return d


_CAR_SUBTYPES = (
    (
        "sedan",
        _car_params(
            hood=(0.88, 0.08),
            belt=(0.95, 0.06),
            deck=(1.0, 0.06),
            roof=(1.45, 0.06),
            cab_a=(0.33, 0.08),
            cab_b=(0.47, 0.06),
            cab_c=(0.68, 0.05),
            cab_d=(0.82, 0.04),
        ),
    ),
    (
        "hatchback",
        _car_params(
            length=(4.0, 0.1),
            hood=(0.85, 0.08),
            belt=(0.95, 0.06),
            deck=(1.0, 0.06),
            roof=(1.47, 0.06),
            cab_a=(0.30, 0.08),
            cab_b=(0.47, 0.06),
            cab_c=(0.72, 0.04),
            cab_d=(0.96, 0.01),
            axle_f=(0.16, 0.1),
            axle_r=(0.84, 0.03),
        ),
    ),
    (
        "suv",
        _car_params(
            length=(4.7, 0.1),
            width=(1.9, 0.06),
            z_bottom=(0.5, 0.12),
            hood=(1.15, 0.06),
            belt=(1.22, 0.06),
            deck=(1.28, 0.06),
            roof=(1.85, 0.06),
            wheel_r=(0.42, 0.08),
            wheel_w=(0.28, 0.12),
            cab_a=(0.30, 0.08),
            cab_b=(0.40, 0.06),
            cab_c=(0.93, 0.02),
            cab_d=(0.95, 0.01),
            spare=(1, 0),
            rails=(1, 0),
        ),
    ),
    (
        "pickup",
        _car_params(
            length=(5.3, 0.1),
            width=(1.95, 0.06),
            z_bottom=(0.45, 0.12),
            hood=(1.15, 0.06),
            belt=(1.2, 0.06),
            deck=(0.95, 0.06),
            roof=(1.85, 0.05),
            wheel_r=(0.4, 0.08),
            cab_a=(0.30, 0.06),
            cab_b=(0.38, 0.06),
            cab_c=(0.55, 0.04),
            cab_d=(0.58, 0.02),
            axle_f=(0.16, 0.1),
            axle_r=(0.78, 0.04),
            step=(1, 0),
            bed=(1, 0),
            pillar=(0, 0),
        ),
    ),
    (
        "van",
        _car_params(
            length=(4.9, 0.1),
            width=(1.95, 0.06),
            z_bottom=(0.35, 0.12),
            hood=(0.95, 0.08),
            belt=(1.05, 0.06),
            deck=(1.2, 0.06),
            roof=(1.95, 0.06),
            wheel_r=(0.34, 0.08),
            cab_a=(0.12, 0.1),
            cab_b=(0.30, 0.06),
            cab_c=(0.97, 0.005),
            cab_d=(0.99, 0.003),
            axle_f=(0.13, 0.1),
            axle_r=(0.83, 0.03),
            panel_from=(0.34, 0.05),
            pillar=(0, 0),
            cab_hw_top=(0.84, 0.04),
        ),
    ),
)


def _build(p: dict) -> Parts:
    return _car(_car_fix(p))


FAMILY = ShapeFamily(
    part_names=CAR_PARTS,
    subtypes=_CAR_SUBTYPES,
    builders={name: _build for name, _ in _CAR_SUBTYPES},
    palette={
        "body": ((0.7, 0.1, 0.1), (0.0, 1.0), (0.1, 0.9), (0.35, 0.95)),
        "window": ((0.12, 0.15, 0.2), (0.5, 0.7), (0.1, 0.4), (0.08, 0.3)),
        "tyre": ((0.06, 0.06, 0.06), (0.0, 1.0), (0.0, 0.1), (0.03, 0.14)),
        "rim": ((0.7, 0.7, 0.72), (0.0, 1.0), (0.0, 0.08), (0.45, 0.9)),
        "headlight": ((0.95, 0.95, 0.85), (0.1, 0.18), (0.0, 0.25), (0.85, 1.0)),
        "taillight": ((0.8, 0.05, 0.05), (0.97, 1.03), (0.75, 1.0), (0.6, 0.95)),
        "bumper": ((0.2, 0.2, 0.2), (0.0, 1.0), (0.0, 0.15), (0.1, 0.6)),
        "grille": ((0.1, 0.1, 0.1), (0.0, 1.0), (0.0, 0.1), (0.05, 0.3)),
    },
    shared_colour={"bumper": ("body", 0.3)},
    keypoint_names=CAR_KEYPOINTS,
)
