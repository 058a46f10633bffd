"""What dense image matching makes of the scene: the points of one epoch.

The model, per candidate point (positions are uniform; their density is the
matcher's nominal output density on well-textured surfaces):

* Over a canopy the matcher sees the top layer: the point lies a random depth
  into the canopy (exponential, mean ``pen`` times its height) with noise that
  grows with height and with the canopy's texture (``k_tex``).
* In a gap (between rows, in tramlines, in small random openings) the ground
  is seen only if both views of a stereo pair look past the gap's edges. With
  view angle ``theta`` from the vertical and distance ``e`` to the nearest
  canopy edge, the matched surface lies at ``h_edge - e / tan(theta)`` above
  the ground, not below it: narrow gaps between tall plants are bridged, wide
  ones show ground. Occluded gap points often fail to match at all.
* Height steps (field and hedge edges, ditch banks) are smeared: a share of the
  points within the matching window takes a value part-way to the other side.
* Points are lost in shadows (north of hedges, trees and tall fields), over
  uniform texture (moist seedbeds, asphalt, flowering rapeseed), over water, in
  moving canopies (wind) and in drawn holes; water also mirrors points below.
* Blunders (single points metres off) and blobs (clusters of mismatched points
  above or below the surface) are added; the epoch carries a constant vertical
  georeferencing offset and a smooth, spatially correlated error.
"""

import numpy as np

from .crops import COVER


def match(world, k: int, x: np.ndarray, y: np.ndarray, rng: np.random.Generator):
    """Matched points of epoch index ``k`` (0 or 1) from candidate positions ``x``, ``y``.

    Returns
    -------
    tuple of numpy.ndarray
        ``x``, ``y``, ``z`` of the points that survive, float64.
    """
    ep = world._epochs[k]
    # Holes and density patches need no cover: thin first so the rest costs less.
    accept = (1.0 - world._holes[k].nearest(x, y)) * np.clip(
        1.0 + ep["dens_amp"] * world._dens[k](x, y), 0.4, 1.0)
    keep = rng.random(x.size) < accept
    x, y = x[keep], y[keep]
    n = x.size

    loc = world._locate(x, y)
    ground = world._ground(loc, k)
    stand = world._stand(loc, k)
    h, h_edge, gap = world._canopy(loc, stand, k)

    tan = np.tan(np.radians(rng.uniform(ep["theta"][0], ep["theta"][1], n)))
    structural = np.isfinite(gap)
    random_gap = ~structural & (h > 0) & (rng.random(n) < stand["p_open"])
    in_gap = structural | random_gap
    edge = np.where(structural, gap, rng.random(n) * stand["w_gap"] / 2)
    seen_from = np.where(structural, h_edge, h)
    gap_height = np.maximum(seen_from - edge / tan, 0.0)
    depth = np.minimum(rng.exponential(1.0, n) * stand["pen"], 1.0)
    wind = ep["wind"]
    # A canopy moving in the wind is matched a little low (leaves bent over).
    canopy_height = h * (1.0 - depth) * np.where(h > 0.5, 1.0 - 0.06 * wind, 1.0)
    above = np.where(in_gap, gap_height, canopy_height)

    shadow = world._shadow[k].nearest(x, y).astype(np.float64)
    sigma = (ep["sigma"] * stand["sigf"] * (1.0 + 0.8 * shadow)
             + stand["k_tex"] * above * (1.0 + wind))
    z = (ground + above + sigma * rng.standard_normal(n)
         + ep["corr_amp"] * world._corr[k](x, y) * (1.0 + above) + ep["offset"])

    # Edge smearing: compare the smooth surface here and at a point within the window.
    radius = ep["smear_radius"]
    r = radius * np.sqrt(rng.random(n))
    phi = rng.uniform(0.0, 2 * np.pi, n)
    surface = world._surface[k]
    step = surface(x + r * np.cos(phi), y + r * np.sin(phi)) - surface(x, y)
    smear = (np.abs(step) > 0.25) & (rng.random(n) < ep["smear_prob"])
    z[smear] += (rng.random(n) * (1.0 - r / radius) * step)[smear]

    lose = stand["drop"] + shadow * ep["shadow_drop"]
    lose = lose + np.where(in_gap & (above > 0.02), ep["gap_fail"], 0.0)
    lose = lose + np.where(~in_gap, 0.25 * wind * np.clip(h / 2.0, 0.0, 1.0), 0.0)
    uniform = np.isin(stand["label"], (COVER["bare"], COVER["road"]))
    uniform &= world._uniform[k](x, y) > ep["uniform_q"]
    lose = lose + np.where(uniform, ep["uniform_drop"], 0.0)
    keep = rng.random(n) >= lose
    x, y, z, label = x[keep], y[keep], z[keep], stand["label"][keep]
    n = x.size

    # Still water mirrors the sky and the banks: part of what survives lies below ground.
    mirror = (label == COVER["water"]) & (rng.random(n) < 0.5)
    z[mirror] -= rng.uniform(0.3, 3.0, int(mirror.sum()))

    blob = world._blob_ids[k].nearest(x, y).astype(np.intp)
    inside = np.nonzero(blob >= 0)[0]
    if inside.size:
        b = world._blob_table[k][blob[inside]]
        r2 = ((x[inside] - b[:, 0]) ** 2 + (y[inside] - b[:, 1]) ** 2) / b[:, 2] ** 2
        take = (rng.random(inside.size) < b[:, 4]) & (r2 < 1.0)
        bump = b[:, 3] * (1.0 - r2) + 0.05 * np.abs(b[:, 3]) * rng.standard_normal(inside.size)
        z[inside[take]] += bump[take]

    count = rng.binomial(n, ep["blunder_rate"]) if n else 0
    idx = rng.integers(0, max(n, 1), count)
    sign = np.where(rng.random(count) < 0.7, 1.0, -1.0)
    z[idx] += sign * np.exp(rng.uniform(np.log(0.3), np.log(15.0), count))
    return x, y, z
