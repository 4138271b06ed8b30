"""Embedded synthetic rig scenes: procedurally generated, seeded, ray-cast exactly.

A scene is a room (a box seen from inside: walls, floor, ceiling) with boxes, spheres and
vertical panels in front of its walls, some close to the rig so that cameras occlude each other
(where the paper's confidence matters). Surfaces carry view-independent procedural texture
(multi-octave value noise on the 3D point, stripes, a base colour per object, Lambert shading
from a fixed light), so a point has the same colour in every camera that sees it.

:func:`render` ray-casts every pixel of every camera of a :class:`~fastsweep.Rig` through its
model's exact unprojection (no rasteriser approximation); :func:`ground_truth` casts the
equirect rays from the rig centre and returns the inverse-depth index map and the normals (SPEC
§1 grid). The default rig reproduces the OmniMVS synthetic rig's geometry: four 220° OCam
cameras of 800×768 (W × H) with the poses of the public ``sunny`` config (0.6 m from the centre,
looking out along ±x and ±z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .cameras import OCamModel, Rig
from .geometry import equirect_rays

__all__ = ["default_rig", "Scene", "random_scene", "render", "ground_truth", "SyntheticFrame", "make_frame", "cast",
           "camera_rays", "SceneBatch"]

_LIGHT = torch.tensor([0.3, -1.0, 0.2], dtype=torch.float64)  # towards the light: above (y is down)
_LIGHT = _LIGHT / _LIGHT.norm()


def _equidistant_ocam(f: float, h: int, w: int, max_fov: float = 220.0) -> OCamModel:
    """An OCam model of an equidistant lens (ρ = f·α, α the angle from the axis).

    ``inv_poly`` is exact (θ = α − π/2, so ρ = f·π/2 + f·θ); ``poly`` (the direct z(ρ) of the
    OmniMVS unprojection option) is a least-squares fit of ``z = −ρ / tan(ρ/f)``.
    """
    rho = np.linspace(1e-3, f * math.radians(max_fov / 2), 400)
    z = -rho / np.tan(rho / f)
    poly = np.polynomial.polynomial.polyfit(rho, z, 6)
    return OCamModel(inv_poly=[f * math.pi / 2, f], poly=poly.tolist(), center=[(h - 1) / 2, (w - 1) / 2],
                     affine=[1.0, 0.0, 0.0], image_size=(h, w), max_fov=max_fov)


def default_rig(scale: float = 1.0, min_depth: float = 1.0) -> Rig:
    """Four 220° cameras of ``800·scale × 768·scale`` (W × H) with the OmniMVS synthetic rig's poses.

    ``scale`` < 1 renders smaller images of the same lenses (for quick demos and tests).
    """
    h, w = int(round(768 * scale)), int(round(800 * scale))
    f = 196.0 * scale
    cam = _equidistant_ocam(f, h, w)
    poses = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.6],
        [0.0, math.pi / 2, 0.0, 0.6, 0.0, 0.0],
        [0.0, math.pi, 0.0, 0.0, 0.0, -0.6],
        [0.0, -math.pi / 2, 0.0, -0.6, 0.0, 0.0],
    ]
    return Rig([cam] * 4, poses, min_depth=min_depth)


# ---- the intersector: one set of formulas for one scene or many ---------------------------------
# Each primitive returns (t, outward normal) for rays o + t·d (t = inf where missed). Parameters
# come either as one scene's ((3,), scalars: broadcast over the rays) or per ray ((N, 3), (N,):
# SceneBatch gathers each ray's scene), so one scene and a batch of scenes share every formula.


def _room(o, d, lo, hi):
    """Inside of an axis-aligned box: the exit distance; normal points into the room."""
    t1 = (lo - o) / d
    t2 = (hi - o) / d
    tmax = torch.maximum(t1, t2)
    t, axis = tmax.min(-1)
    n = torch.zeros_like(o)
    n.scatter_(-1, axis[:, None], -torch.sign(d.gather(-1, axis[:, None])))
    return t, n


def _box(o, d, centre, half, R):
    """A box of half sizes ``half`` at ``centre``, box-to-world rotation ``R`` ((3, 3) or (N, 3, 3))."""
    ol = ((o - centre)[:, :, None] * R).sum(1)  # (o − c) @ R, row vectors
    dl = (d[:, :, None] * R).sum(1)
    inv = 1.0 / dl
    t1 = (-half - ol) * inv
    t2 = (half - ol) * inv
    tmin = torch.minimum(t1, t2)
    tmax = torch.maximum(t1, t2)
    tn, axis = tmin.max(-1)
    tf = tmax.min(-1).values
    hit = (tn <= tf) & (tn > 1e-6)
    t = torch.where(hit, tn, torch.full_like(tn, math.inf))
    nl = torch.zeros_like(o)
    nl.scatter_(-1, axis[:, None], -torch.sign(dl.gather(-1, axis[:, None])))
    return t, (R * nl[:, None, :]).sum(-1)  # nl @ R.T


def _sphere(o, d, centre, radius):
    oc = o - centre
    b = (oc * d).sum(-1)
    c = (oc * oc).sum(-1) - radius * radius
    disc = b * b - c
    t = -b - torch.sqrt(disc.clamp_min(0))
    hit = (disc >= 0) & (t > 1e-6)
    t = torch.where(hit, t, torch.full_like(t, math.inf))
    n = (oc + t[:, None] * d) / radius[..., None]
    return t, n


def _panel(o, d, centre, normal, u_axis, half_u, half_v):
    """A vertical rectangle (both sides visible); normal given, v axis is vertical."""
    v_axis = torch.tensor([0.0, 1.0, 0.0], dtype=o.dtype, device=o.device)
    denom = (d * normal).sum(-1)
    t = ((centre - o) * normal).sum(-1) / denom
    p = o + t[:, None] * d - centre
    inside = ((p * u_axis).sum(-1).abs() <= half_u) & ((p * v_axis).sum(-1).abs() <= half_v)
    hit = inside & (t > 1e-6) & torch.isfinite(t)
    t = torch.where(hit, t, torch.full_like(t, math.inf))
    return t, normal



@dataclass
class Scene:
    """Primitives and their texture parameters; build with :func:`random_scene`."""

    room_lo: list
    room_hi: list
    objects: list = field(default_factory=list)  # dicts: kind, params, colour, salt
    seed: int = 0
    noise_table: torch.Tensor = None

    def intersect(self, o: torch.Tensor, d: torch.Tensor):
        """Nearest hit of rays ``o, d: (N, 3)``: distance ``(N,)``, outward normal ``(N, 3)``,
        surface id ``(N,)`` (0 = room)."""
        return SceneBatch([self], device=o.device, dtype=o.dtype).intersect(o, d)

    def shade(self, p: torch.Tensor, n: torch.Tensor, sid: torch.Tensor) -> torch.Tensor:
        """View-independent RGB in [0, 1] of surface points ``p (N, 3)`` -> ``(N, 3)``."""
        return SceneBatch([self], device=p.device, dtype=p.dtype).shade(p, n, sid)

    room_colour: list = field(default_factory=lambda: [0.85, 0.8, 0.7])


def random_scene(seed: int = 0, n_boxes: int = 5, n_spheres: int = 3, n_panels: int = 3) -> Scene:
    """A room of 8–16 m with objects 1.3–5 m from the rig centre (two or more within 2 m).

    Every object keeps at least 0.5 m from the cameras (0.6 m from the centre) and stays inside
    the room; the same seed gives the same scene.
    """
    g = np.random.default_rng(seed)
    hx, hz = g.uniform(4.0, 8.0, 2)
    room_lo = [-hx, -g.uniform(2.2, 3.5), -hz]
    room_hi = [hx, g.uniform(1.2, 1.8), hz]  # y down: the floor is below the rig
    objects = []

    def place(extent, near):
        r = g.uniform(1.3, 2.0) if near else g.uniform(2.0, min(hx, hz) - extent - 0.3)
        r = max(r, 0.6 + 0.5 + extent)
        a = g.uniform(0, 2 * math.pi)
        return [r * math.cos(a), r * math.sin(a)]

    def colour():
        hue = g.uniform(0, 1)
        rgb = np.array([abs(hue * 6 - 3) - 1, 2 - abs(hue * 6 - 2), 2 - abs(hue * 6 - 4)]).clip(0, 1)
        return (0.35 + 0.65 * rgb * g.uniform(0.6, 1.0)).tolist()

    k = 0
    for _ in range(n_boxes):
        half = g.uniform(0.2, 0.6, 3)
        x, z = place(float(np.linalg.norm(half[[0, 2]])), near=k < 2)
        k += 1
        y = room_hi[1] - half[1] if g.uniform() < 0.6 else g.uniform(-1.0, 0.8)  # on the floor or floating
        objects.append({"kind": "box", "params": {"centre": [x, float(y), z], "half": half.tolist(),
                                                   "yaw": float(g.uniform(0, math.pi))}, "colour": colour()})
    for _ in range(n_spheres):
        rad = float(g.uniform(0.25, 0.6))
        x, z = place(rad, near=k < 2)
        k += 1
        objects.append({"kind": "sphere", "params": {"centre": [x, float(g.uniform(-1.0, 1.0)), z], "radius": rad},
                        "colour": colour()})
    for _ in range(n_panels):
        hu, hv = float(g.uniform(0.4, 1.0)), float(g.uniform(0.5, 1.0))
        x, z = place(hu, near=False)
        yaw = g.uniform(0, math.pi)
        normal = [math.cos(yaw), 0.0, math.sin(yaw)]
        u_axis = [-math.sin(yaw), 0.0, math.cos(yaw)]
        objects.append({"kind": "panel", "params": {"centre": [x, float(g.uniform(-0.8, 0.5)), z], "normal": normal,
                                                     "u_axis": u_axis, "half_u": hu, "half_v": hv},
                        "colour": colour()})
    table = torch.from_numpy(g.uniform(0, 1, 1 << 16))
    return Scene(room_lo=room_lo, room_hi=room_hi, objects=objects, seed=seed, noise_table=table)


def render(scene: Scene, rig: Rig, device=None, dtype=torch.float32, chunk: int = 1 << 20):
    """Ray-cast every camera: images ``(K, h, w, 3)`` float in [0, 1] (0 outside the FoV) and
    valid masks ``(K, h, w)`` bool. Rays leave each camera's centre along the exact
    unprojection of each pixel centre."""
    images, masks = [], []
    for k, cam in enumerate(rig.cameras):
        h, w = cam.image_size
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=device),
                              torch.arange(w, dtype=torch.float64, device=device), indexing="ij")
        rays = cam.unproject(torch.stack([u, v], -1).reshape(-1, 2))
        valid = torch.isfinite(rays).all(-1)
        d = (rays[valid] @ rig.rotations[k].to(rays.device).T).to(dtype)
        o = rig.translations[k].to(d.device, dtype).expand_as(d)
        rgb = torch.zeros(h * w, 3, dtype=dtype, device=d.device)
        cols = []
        for s in range(0, d.shape[0], chunk):
            cols.append(cast(scene, o[s:s + chunk], d[s:s + chunk], chunk=chunk)[0])
        rgb[valid] = torch.cat(cols) if cols else rgb[valid]
        images.append(rgb.reshape(h, w, 3))
        masks.append(valid.reshape(h, w))
    return torch.stack(images), torch.stack(masks)


def cast(scene: Scene, origins: torch.Tensor, dirs: torch.Tensor, chunk: int = 1 << 20):
    """Ray-cast ``scene`` along rays ``origins, dirs: (N, 3)`` (rig frame, ``dirs`` unit):
    colour ``(N, 3)``, hit distance ``(N,)`` and outward normal ``(N, 3)``, in the rays' dtype and
    device. :func:`render` and :func:`ground_truth` are this on camera / equirect rays; callers
    that render many scenes with one rig keep the rays and call this (no unprojection per scene).
    """
    return SceneBatch([scene], device=dirs.device, dtype=dirs.dtype).cast(origins, dirs, None, chunk=chunk)


# ---- scenes cast together ---------------------------------------------------------------------------
# On a GPU a cast is ~2000 small elementwise kernels whatever the ray count, so scenes cast one
# by one cost launch time, not arithmetic. Scenes of one layout (the same object kinds in the
# same order, as every random_scene() with default counts) are cast together: each ray carries
# its scene's index and gathers that scene's parameters. One scene takes its parameters as they
# are (broadcast, no gather): on the CPU the per-ray gathers cost more than they save.


class SceneBatch:
    """Scenes of one layout, cast together: ``SceneBatch(scenes).cast(o, d, scene)``.

    ``scenes``: :class:`Scene` objects whose object kinds match one by one (every
    :func:`random_scene` with its default counts does); :meth:`cast` equals :func:`cast` of
    ``scenes[scene[i]]`` for every ray i (the same formulas; :func:`cast` is a SceneBatch of one).
    """

    def __init__(self, scenes, device=None, dtype=torch.float32):
        scenes = list(scenes)
        if not scenes:
            raise ValueError("scenes: expected at least one scene")
        kinds = [ob["kind"] for ob in scenes[0].objects]
        for sc in scenes[1:]:
            if [ob["kind"] for ob in sc.objects] != kinds:
                raise ValueError("scenes: SceneBatch needs scenes of one layout (the same object kinds in order)")
        sizes = {sc.noise_table.numel() for sc in scenes}
        if len(sizes) != 1 or (sizes.pop() & (scenes[0].noise_table.numel() - 1)):
            raise ValueError("scenes: noise tables must have one power-of-two size")
        self.kinds, self.n = kinds, len(scenes)
        self.device, self.dtype = device, dtype

        def T(x):
            return torch.tensor(x, dtype=dtype, device=device)

        self.room_lo = T([sc.room_lo for sc in scenes])
        self.room_hi = T([sc.room_hi for sc in scenes])
        self.params = []
        for i, kind in enumerate(kinds):
            ps = [sc.objects[i]["params"] for sc in scenes]
            if kind == "box":
                R = [[[math.cos(p["yaw"]), 0.0, math.sin(p["yaw"])], [0.0, 1.0, 0.0],
                      [-math.sin(p["yaw"]), 0.0, math.cos(p["yaw"])]] for p in ps]
                self.params.append({"centre": T([p["centre"] for p in ps]), "half": T([p["half"] for p in ps]),
                                    "R": T(R)})
            elif kind == "sphere":
                self.params.append({"centre": T([p["centre"] for p in ps]), "radius": T([p["radius"] for p in ps])})
            else:
                self.params.append({k: T([p[k] for p in ps]) for k in ("centre", "normal", "u_axis", "half_u",
                                                                       "half_v")})
        self.colours = T([[sc.room_colour] + [ob["colour"] for ob in sc.objects] for sc in scenes])  # (S, n+1, 3)
        self.table_size = scenes[0].noise_table.numel()
        self.tables = torch.stack([sc.noise_table for sc in scenes]).to(device, dtype).reshape(-1)

    def _pick(self, v: torch.Tensor, scene):
        """Scene parameters for the rays: broadcast for one scene, gathered per ray otherwise."""
        return v[0] if scene is None or self.n == 1 else v[scene]

    def intersect(self, o, d, scene=None):
        """Nearest hit of rays ``o, d (N, 3)`` of scenes ``scene (N,)`` long (None: scene 0 for
        all): distance ``(N,)``, outward normal ``(N, 3)``, surface id ``(N,)`` (0 = room)."""
        t, n = _room(o, d, self._pick(self.room_lo, scene), self._pick(self.room_hi, scene))
        sid = torch.zeros(o.shape[0], dtype=torch.long, device=o.device)
        for i, (kind, p) in enumerate(zip(self.kinds, self.params), start=1):
            q = {k: self._pick(v, scene) for k, v in p.items()}
            if kind == "box":
                ti, ni = _box(o, d, q["centre"], q["half"], q["R"])
            elif kind == "sphere":
                ti, ni = _sphere(o, d, q["centre"], q["radius"])
            else:
                ti, ni = _panel(o, d, q["centre"], q["normal"], q["u_axis"], q["half_u"], q["half_v"])
            closer = ti < t
            t = torch.where(closer, ti, t)
            n = torch.where(closer[:, None], ni, n)
            sid = torch.where(closer, torch.full_like(sid, i), sid)
        return t, n, sid

    def _noise(self, p, freq, salt, base):
        q = p * freq
        i = torch.floor(q)
        f = q - i
        s = f * f * (3 - 2 * f)
        i = i.long()
        acc = torch.zeros(p.shape[0], dtype=p.dtype, device=p.device)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    h = ((i[:, 0] + dx) * 73856093) ^ ((i[:, 1] + dy) * 19349663) ^ ((i[:, 2] + dz) * 83492791) ^ salt
                    val = self.tables[base + (h & (self.table_size - 1))]
                    wx = s[:, 0] if dx else 1 - s[:, 0]
                    wy = s[:, 1] if dy else 1 - s[:, 1]
                    wz = s[:, 2] if dz else 1 - s[:, 2]
                    acc = acc + val * wx * wy * wz
        return acc

    def shade(self, p, n, sid, scene=None):
        """View-independent RGB in [0, 1] of surface points ``p (N, 3)`` with normals ``n`` and
        surface ids ``sid`` of scenes ``scene`` -> ``(N, 3)``."""
        base_colour = self._pick(self.colours, scene)[sid] if scene is None or self.n == 1 \
            else self.colours[scene, sid]
        salts = torch.tensor([7919 * (k + 1) for k in range(len(self.kinds) + 1)], device=p.device)
        salt = salts[sid]
        base = 0 if scene is None or self.n == 1 else scene * self.table_size
        fbm = torch.zeros(p.shape[0], dtype=p.dtype, device=p.device)
        amp, tot = 1.0, 0.0
        for octave, freq in enumerate((1.1, 2.3, 4.9, 9.7)):
            fbm = fbm + amp * self._noise(p + 0.37 * octave, freq, int(octave * 1013), base)
            tot += amp
            amp *= 0.7
        fbm = ((fbm / tot - 0.5) * 2.2 + 0.5).clamp(0, 1)  # value noise averages out: stretch it
        # a second, object-dependent pattern: stripes along a direction that depends on the object
        ang = salt.to(p.dtype) * 0.618
        stripe_dir = torch.stack([torch.cos(ang), 0.5 * torch.sin(3 * ang), torch.sin(ang)], -1)
        stripes = 0.5 + 0.5 * torch.sin(9.0 * (p * stripe_dir).sum(-1) + 4.0 * fbm)
        tex = 0.15 + 0.75 * fbm + 0.1 * stripes
        light = 0.45 + 0.55 * (n * _LIGHT.to(p.device, p.dtype)).sum(-1).clamp_min(0)
        rgb = base_colour * tex[:, None] * light[:, None]
        # colour noise, a different field per channel: the same grey never repeats in another hue
        tint = torch.stack([self._noise(p, 1.7, 555 + 97 * c, base) + 0.5 * self._noise(p, 3.9, 777 + 31 * c, base)
                            for c in range(3)], -1) / 1.5
        tint = 0.45 * (tint - 0.5) * light[:, None]
        return (rgb + tint).clamp(0, 1)

    def cast(self, origins, dirs, scene=None, chunk: int = 1 << 21):
        """Rays ``origins, dirs (N, 3)`` of scenes ``scene (N,)`` long (None: scene 0 for all) ->
        colour ``(N, 3)``, distance ``(N,)``, outward normal ``(N, 3)``, in the rays' device."""
        if origins.shape != dirs.shape or dirs.ndim != 2 or dirs.shape[-1] != 3 or \
                (scene is not None and scene.shape != dirs.shape[:1]):
            raise ValueError(f"origins, dirs, scene: expected (N, 3), (N, 3), (N,), got {tuple(origins.shape)}, "
                             f"{tuple(dirs.shape)}, {tuple(scene.shape)}")
        if dirs.dtype != self.dtype:
            raise ValueError(f"dirs: expected {self.dtype} like the SceneBatch, got {dirs.dtype}")
        if dirs.shape[0] == 0:
            return dirs.new_zeros(0, 3), dirs.new_zeros(0), dirs.new_zeros(0, 3)
        outs = []
        for s in range(0, dirs.shape[0], chunk):
            o, d = origins[s:s + chunk], dirs[s:s + chunk]
            sc = None if scene is None else scene[s:s + chunk]
            t, n, sid = self.intersect(o, d, sc)
            p = o + t[:, None] * d
            outs.append((self.shade(p, n, sid, sc), t, n))
        return tuple(torch.cat(x) for x in zip(*outs))


def camera_rays(rig: Rig, device=None, dtype=torch.float32):
    """The rays that :func:`render` casts, for every camera at once.

    Returns ``valid (K, h, w)`` bool (pixel inside the FoV) and, for the valid pixels in
    ``valid``'s order, ``origins, dirs: (N, 3)`` in the rig frame (``dtype``): camera centres and
    the rotated exact unprojections of the pixel centres.
    """
    valid, origins, dirs = [], [], []
    for k, cam in enumerate(rig.cameras):
        h, w = cam.image_size
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=device),
                              torch.arange(w, dtype=torch.float64, device=device), indexing="ij")
        rays = cam.unproject(torch.stack([u, v], -1).reshape(-1, 2))
        ok = torch.isfinite(rays).all(-1)
        d = (rays[ok] @ rig.rotations[k].to(rays.device).T).to(dtype)
        valid.append(ok.reshape(h, w))
        dirs.append(d)
        origins.append(rig.translations[k].to(d.device, dtype).expand_as(d))
    shapes = {tuple(m.shape) for m in valid}
    if len(shapes) != 1:
        raise ValueError(f"rig: camera_rays needs one image size for all cameras, got {shapes}")
    return torch.stack(valid), torch.cat(origins), torch.cat(dirs)


def ground_truth(scene: Scene, H: int, W: int, num_indices: int, min_depth: float, phi_max_deg: float = 45.0,
                 device=None) -> dict:
    """Ground truth at the rig centre on the equirect grid (SPEC §1).

    Returns ``index (H, W)`` float32 fractional inverse-depth index (``q_min = 0``), ``depth
    (H, W)`` metres along each unit ray, ``normals (3, H, W)`` unit, facing the rig centre,
    ``valid (H, W)`` bool (depth ≥ min_depth), ``colour (3, H, W)`` the surface colour.
    """
    rays = equirect_rays(H, W, phi_max_deg, dtype=torch.float64, device=device).reshape(-1, 3)
    o = torch.zeros_like(rays)
    col, t, n = cast(scene, o, rays)
    n = torch.where(((n * rays).sum(-1) > 0)[:, None], -n, n)
    index = (num_indices - 1) * min_depth / t
    return {
        "index": index.reshape(H, W).float(),
        "depth": t.reshape(H, W).float(),
        "normals": n.reshape(H, W, 3).permute(2, 0, 1).float(),
        "valid": (t >= min_depth).reshape(H, W),
        "colour": col.reshape(H, W, 3).permute(2, 0, 1).float(),
    }


@dataclass
class SyntheticFrame:
    """One rendered frame: the rig, its images ``(K, h, w, 3)``, masks ``(K, h, w)`` and the
    scene (ground truth at any output size comes from :func:`ground_truth`)."""

    rig: Rig
    scene: Scene
    images: torch.Tensor
    masks: torch.Tensor


def make_frame(seed: int = 0, scale: float = 0.5, min_depth: float = 1.0) -> SyntheticFrame:
    """The embedded default scene: :func:`random_scene` of ``seed`` rendered into
    :func:`default_rig` at ``scale``."""
    rig = default_rig(scale, min_depth=min_depth)
    scene = random_scene(seed)
    images, masks = render(scene, rig)
    return SyntheticFrame(rig, scene, images, masks)
