"""Test-time visual perturbations for the robustness study (dirty lens, defocus, gray table, cold/warm light).

A perturbation plugs into an environment through two calls (see :class:`Perturbation`):

* ``on_reset(env, rng)`` after every reset, once the simulator model of the new episode is built. Changes
  to the scene itself (the table's colour, the lights) are made here, in the MuJoCo model.
* ``apply_images(images, rng)`` on every render, with the camera images as the policy sees them (camera
  name -> HxWx3 uint8). Changes to what a camera records (a dirty or out-of-focus lens) are made here.

``rng`` is the episode's numpy Generator (seeded by the episode seed), so everything random (the smudge
pattern) is fixed per episode and reproducible. :func:`get_perturbation` builds one by name:

========== ============================================= ========================= =====================
name       what it does                                  ``strength`` (default)    where
========== ============================================= ========================= =====================
none       nothing                                       (ignored)                 -
smudge     soft, semi-opaque dirt blotches on the lens   peak opacity (0.85)       pixels, agentview
defocus    out-of-focus lens: disk blur                  radius, px @128 px (2.5)  pixels, agentview
gray_table the table's texture turned gray (keeps grain) blend to gray (1.0)       simulator (texture)
cold       bluish light colour                           tint amount (1.0)         simulator (lights)
warm       yellowish light colour                        tint amount (1.0)         simulator (lights)
========== ============================================= ========================= =====================

Lengths in pixels are given for a 128-pixel-wide image and scale with the image width. LIBERO rebuilds the
MuJoCo model at every reset (robosuite's hard reset), so changes made to the model in ``on_reset`` last one
episode and never accumulate. See ``docs/perturbations.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Image width (pixels) that the pixel-length parameters refer to; they scale linearly with the width.
REFERENCE_WIDTH = 128

#: Body names of the table (or desk) in LIBERO's scenes: kitchen and tabletop scenes ``table``, living
#: room ``living_room_table`` (empty) / its child ``living_room_table_col`` (the visual mesh), study
#: ``study_table``, coffee-table scenes ``coffee_table``. Floor scenes have no table.
TABLE_BODIES: tuple[str, ...] = (
    "table",
    "living_room_table",
    "living_room_table_col",
    "study_table",
    "coffee_table",
)

#: Rec. 709 luma weights (the brightness of a colour), used to turn a texture gray.
LUMA = np.array([0.2126, 0.7152, 0.0722])


class PerturbationError(RuntimeError):
    """A perturbation cannot be applied to this environment (no simulator, no table, ...)."""


class Perturbation:
    """Base class and interface: a named, seeded test-time change of what the policy sees.

    Subclasses override one or both hooks; the defaults do nothing. ``on_reset`` may change the simulator
    model of the episode just built; ``apply_images`` returns new images (it never writes into its input).
    """

    name: str = "none"

    def on_reset(self, env: Any, rng: np.random.Generator) -> None:
        """Called after each reset, with the freshly built simulator model (``env.sim``)."""

    def apply_images(self, images: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Called on every render with camera name -> HxWx3 uint8 images; returns the perturbed images."""
        return images

    def __repr__(self) -> str:  # dataclass subclasses override this
        return f"{type(self).__name__}()"


class NoPerturbation(Perturbation):
    """The identity: clean images, unchanged scene."""

    name = "none"


# --------------------------------------------------------------------------------------- image helpers
def _check_image(camera: str, img: np.ndarray) -> None:
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"camera {camera!r}: expected an HxWx3 uint8 image, got shape {img.shape} {img.dtype}")


def _scaled(length_px: float, width: int) -> float:
    return float(length_px) * width / REFERENCE_WIDTH


def _convolve(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """2-D convolution of an HxWxC float image with a small odd-sized kernel (edges reflected)."""
    kh, kw = kernel.shape
    ph, pw = kh // 2, kw // 2
    h, w = img.shape[:2]
    padded = np.pad(img, ((ph, ph), (pw, pw), (0, 0)), mode="reflect")
    out = np.zeros_like(img)
    for dy, dx in zip(*np.nonzero(kernel), strict=True):
        out += kernel[dy, dx] * padded[dy : dy + h, dx : dx + w]
    return out


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of an HxWxC float image (separable, truncated at 3 sigma, edges reflected)."""
    if sigma <= 0:
        return img
    g = _gaussian_1d(sigma)
    return _convolve(_convolve(img, g[None, :]), g[:, None])


def disk_kernel(radius: float, supersample: int = 8) -> np.ndarray:
    """Normalised disk (pillbox) kernel of ``radius`` pixels, edge pixels weighted by their covered area."""
    if radius <= 0:
        return np.ones((1, 1))
    r = int(np.ceil(radius - 1e-9))
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    ys = (np.arange(-r, r + 1)[:, None] + offsets[None, :]).reshape(-1)
    inside = (ys[:, None] ** 2 + ys[None, :] ** 2) <= radius**2
    k = inside.reshape(2 * r + 1, supersample, 2 * r + 1, supersample).mean(axis=(1, 3))
    while k.shape[0] > 1 and not k[0].any():  # the circle can miss the outer ring of pixels
        k = k[1:-1, 1:-1]
    return k / k.sum()


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised 2-D Gaussian kernel (truncated at 3 sigma)."""
    if sigma <= 0:
        return np.ones((1, 1))
    g = _gaussian_1d(sigma)
    return np.outer(g, g)


def _gaussian_1d(sigma: float) -> np.ndarray:
    r = max(1, int(np.ceil(3 * sigma)))
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return g / g.sum()


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------- smudge
@dataclass(eq=False)
class Smudge(Perturbation):
    """A dirty lens: a few soft-edged, semi-opaque blotches of dirt or grease on the camera.

    Each blotch is an irregular ellipse (radius modulated along its outline) with a smooth fall-off to the
    edge and a mottled inside. Where a blotch covers the lens the scene is blurred (``blur`` pixels) and
    mixed with the blotch's dirt colour (``haze``: 0 only blurs, 1 only dirt), with opacity up to
    ``strength``. Dirt colours range from dark brown (mud) to milky gray (grease). The pattern is drawn from
    the episode rng at reset, one independent pattern per camera, and stays fixed for the episode.
    """

    strength: float = 0.85  # peak opacity of a blotch (0..1)
    cameras: tuple[str, ...] = ("agentview",)
    num_blotches: tuple[int, int] = (3, 6)  # inclusive range
    radius: tuple[float, float] = (0.12, 0.26)  # blotch semi-axis range, as a fraction of the image width
    softness: float = 0.6  # width of the soft edge, as a fraction of the blotch radius
    blur: float = 3.0  # Gaussian sigma of the scene seen through dirt, px @128
    haze: float = 0.75
    name: str = field(default="smudge", init=False)
    _pattern: dict[str, list[dict]] | None = field(default=None, init=False, repr=False)
    _masks: dict[tuple[str, int, int], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False
    )

    def __post_init__(self) -> None:
        if not 0.0 <= self.strength <= 1.0:
            raise ValueError(f"Smudge.strength is the blotch opacity and must lie in [0, 1], got {self.strength}")
        lo, hi = self.num_blotches
        if not 0 <= lo <= hi:
            raise ValueError(f"Smudge.num_blotches must be a range (lo <= hi, lo >= 0), got {self.num_blotches}")
        if not 0 < self.radius[0] <= self.radius[1]:
            raise ValueError(f"Smudge.radius must be a range of positive fractions, got {self.radius}")
        if not 0 < self.softness <= 1 or not 0 <= self.haze <= 1 or self.blur < 0:
            raise ValueError(
                "Smudge: softness must lie in (0, 1], haze in [0, 1], blur >= 0; "
                f"got softness={self.softness}, haze={self.haze}, blur={self.blur}"
            )

    def on_reset(self, env: Any, rng: np.random.Generator) -> None:
        self.new_pattern(rng)

    def new_pattern(self, rng: np.random.Generator) -> None:
        """Draw this episode's blotches (done at reset; without a reset, on the first image)."""
        self._pattern = {cam: self._draw_blotches(rng) for cam in self.cameras}
        self._masks = {}

    def _draw_blotches(self, rng: np.random.Generator) -> list[dict]:
        n = int(rng.integers(self.num_blotches[0], self.num_blotches[1] + 1))
        mud, grease = np.array([0.32, 0.26, 0.18]), np.array([0.78, 0.77, 0.74])
        blotches = []
        for _ in range(n):
            u = rng.uniform()
            blotches.append(
                {
                    "center": rng.uniform(0.1, 0.9, size=2),  # (x, y) as fractions of the width / height
                    "radii": rng.uniform(self.radius[0], self.radius[1], size=2),
                    "angle": rng.uniform(0, np.pi),
                    "opacity": rng.uniform(0.6, 1.0),
                    "color": (1 - u) * mud + u * grease + rng.normal(0, 0.03, size=3),
                    # outline wobble: amplitudes and phases of harmonics 2..4 of the radius
                    "wobble": rng.uniform(0.0, 0.08, size=3),
                    "phase": rng.uniform(0, 2 * np.pi, size=3),
                    # mottling inside: a few plane waves
                    "freq": rng.uniform(1.0, 4.0, size=(3, 2)) * rng.choice([-1, 1], size=(3, 2)),
                    "wave_phase": rng.uniform(0, 2 * np.pi, size=3),
                }
            )
        return blotches

    def _mask(self, cam: str, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """(alpha HxW in [0, strength], dirt colour HxWx3 in 0..255) of camera ``cam`` at this size."""
        key = (cam, h, w)
        if key in self._masks:
            return self._masks[key]
        assert self._pattern is not None
        ys, xs = np.mgrid[0:h, 0:w]
        x = (xs + 0.5) / w
        y = (ys + 0.5) / w  # fractions of the width on both axes: round blotches on non-square images
        transmit = np.ones((h, w))
        colour_sum = np.zeros((h, w, 3))
        weight_sum = np.zeros((h, w))
        for b in self._pattern[cam]:
            dx, dy = x - b["center"][0], y - b["center"][1] * h / w
            c, s = np.cos(b["angle"]), np.sin(b["angle"])
            u, v = (c * dx + s * dy) / b["radii"][0], (-s * dx + c * dy) / b["radii"][1]
            theta = np.arctan2(v, u)
            wobble = 1 + sum(
                a * np.cos(k * theta + p) for k, a, p in zip((2, 3, 4), b["wobble"], b["phase"], strict=True)
            )
            d = np.hypot(u, v) / wobble  # 1 on the outline
            t = np.clip((1 - d) / self.softness, 0, 1)
            profile = t * t * (3 - 2 * t)  # smoothstep: soft edge
            waves = sum(
                np.cos(2 * np.pi * (f[0] * x + f[1] * y) + p) for f, p in zip(b["freq"], b["wave_phase"], strict=True)
            )
            mottle = 0.8 + 0.2 * (waves / 3)
            a = np.clip(self.strength * b["opacity"] * profile * mottle, 0, 1)
            transmit *= 1 - a
            colour_sum += a[..., None] * np.clip(b["color"], 0, 1)
            weight_sum += a
        alpha = 1 - transmit
        colour = 255 * colour_sum / np.maximum(weight_sum, 1e-9)[..., None]
        self._masks[key] = (alpha.astype(np.float32), colour.astype(np.float32))
        return self._masks[key]

    def apply_images(self, images: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        if self._pattern is None:
            self.new_pattern(rng)
        out = dict(images)
        for cam in self.cameras:
            if cam not in images:
                continue
            img = images[cam]
            _check_image(cam, img)
            h, w = img.shape[:2]
            alpha, colour = self._mask(cam, h, w)
            f = img.astype(np.float32)
            seen = gaussian_blur(f, _scaled(self.blur, w))
            dirty = (1 - self.haze) * seen + self.haze * colour
            out[cam] = _to_uint8(f + alpha[..., None] * (dirty - f))
        return out


# --------------------------------------------------------------------------------------- defocus
@dataclass(eq=False)
class Defocus(Perturbation):
    """An out-of-focus lens: every pixel is spread over a disk (the defocus point-spread function).

    ``strength`` is the blur radius in pixels for a 128-pixel-wide image (scaled with the width);
    ``kernel="gaussian"`` uses a Gaussian of sigma ``strength / 2`` instead of the disk.
    """

    strength: float = 2.5  # radius, px @128
    cameras: tuple[str, ...] = ("agentview",)
    kernel: str = "disk"
    name: str = field(default="defocus", init=False)

    def __post_init__(self) -> None:
        if self.strength < 0:
            raise ValueError(f"Defocus.strength is a blur radius in pixels and must be >= 0, got {self.strength}")
        if self.kernel not in ("disk", "gaussian"):
            raise ValueError(f"Defocus.kernel must be 'disk' or 'gaussian', got {self.kernel!r}")

    def psf(self, width: int) -> np.ndarray:
        """The point-spread function (normalised kernel) used on an image ``width`` pixels wide."""
        r = _scaled(self.strength, width)
        return disk_kernel(r) if self.kernel == "disk" else gaussian_kernel(r / 2)

    def _blur(self, img: np.ndarray) -> np.ndarray:
        if self.kernel == "gaussian":
            return gaussian_blur(img, _scaled(self.strength, img.shape[1]) / 2)
        return _convolve(img, self.psf(img.shape[1]))

    def apply_images(self, images: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        out = dict(images)
        for cam in self.cameras:
            if cam not in images:
                continue
            img = images[cam]
            _check_image(cam, img)
            out[cam] = _to_uint8(self._blur(img.astype(np.float32)))
        return out


# --------------------------------------------------------------------------------------- simulator helpers
def _sim_of(env: Any, who: str):
    sim = getattr(env, "sim", None)
    if sim is None:
        raise PerturbationError(f"{who} changes the MuJoCo scene and needs an environment with a simulator (env.sim)")
    return sim


def raw_model(sim: Any):
    """The ``mujoco.MjModel`` behind robosuite's wrapper (or the model itself)."""
    model = sim.model
    return getattr(model, "_model", model)


def _render_contexts(sim: Any) -> list:
    contexts = list(getattr(sim, "_render_contexts", None) or [])
    offscreen = getattr(sim, "_render_context_offscreen", None)
    if offscreen is not None and all(offscreen is not c for c in contexts):
        contexts.append(offscreen)
    return contexts


def _name(model, objtype, i: int) -> str:
    import mujoco

    return mujoco.mj_id2name(model, objtype, i) or ""


def table_geoms(model) -> list[int]:
    """Ids of the visual geoms (group 1, rendered) of the scene's table: those of the :data:`TABLE_BODIES`."""
    import mujoco

    bodies = {i for i in range(model.nbody) if _name(model, mujoco.mjtObj.mjOBJ_BODY, i) in TABLE_BODIES}
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies and model.geom_group[g] == 1]


def _texture_slice(model, tex: int) -> slice:
    n = int(model.tex_width[tex]) * int(model.tex_height[tex]) * int(model.tex_nchannel[tex])
    start = int(model.tex_adr[tex])
    end = int(model.tex_adr[tex + 1]) if tex + 1 < model.ntex else len(model.tex_data)
    if start + n > end:
        raise PerturbationError(f"texture {tex}: {n} bytes expected, {end - start} stored")
    return slice(start, start + n)


def gray_texture(data: np.ndarray, nchannel: int, strength: float, gray: float, grain: float) -> np.ndarray:
    """A texture (flat uint8 array, ``nchannel`` >= 3 channels) blended by ``strength`` towards gray.

    The gray version keeps the texture's luminance variation (wood grain) scaled by ``grain`` around the
    mean level ``gray`` (0..1); alpha (a 4th channel) is kept.
    """
    px = data.reshape(-1, nchannel).astype(np.float64) / 255.0
    lum = px[:, :3] @ LUMA
    g = np.clip(gray + grain * (lum - lum.mean()), 0, 1)
    px[:, :3] = (1 - strength) * px[:, :3] + strength * g[:, None]
    return np.clip(np.rint(px * 255), 0, 255).astype(np.uint8).reshape(-1)


# --------------------------------------------------------------------------------------- gray table
@dataclass(eq=False)
class GrayTable(Perturbation):
    """The table's colour changed from the demonstrations: its texture turned gray in the simulator.

    At reset the RGB texture of every material of the table's visual geoms (see :data:`TABLE_BODIES`) is
    replaced in the MuJoCo model by ``(1 - strength) * texture + strength * gray version`` and re-uploaded
    to the renderer; the gray version keeps the wood grain (luminance variation scaled by ``grain``) around
    the level ``gray``. A table geom without a texture gets its rgba blended the same way. Lighting,
    shininess and reflectance are untouched, so shading and shadows stay the same; only the colour changes.
    """

    strength: float = 1.0  # 1: fully gray, 0: unchanged
    gray: float = 0.5  # mean gray level of the table surface (0 black .. 1 white)
    grain: float = 1.0  # fraction of the texture's luminance variation kept
    name: str = field(default="gray_table", init=False)

    def __post_init__(self) -> None:
        for key in ("strength", "gray", "grain"):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"GrayTable.{key} must lie in [0, 1], got {v}")

    def on_reset(self, env: Any, rng: np.random.Generator) -> None:
        import mujoco

        sim = _sim_of(env, "gray_table")
        model = raw_model(sim)
        geoms = table_geoms(model)
        if not geoms:
            where = f"{getattr(env, 'suite', '?')} task {getattr(env, 'task_id', '?')}"
            raise PerturbationError(
                f"gray_table: no table in the scene of {where} "
                f"(looked for the visual geoms of the bodies {TABLE_BODIES})"
            )
        rgb_role = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
        textures: set[int] = set()
        for g in geoms:
            mat = int(model.geom_matid[g])
            tex = int(model.mat_texid[mat, rgb_role]) if mat >= 0 else -1
            if tex >= 0:
                textures.add(tex)
            else:  # untextured: the colour is the geom's rgba (or its material's)
                rgba = model.geom_rgba[g] if mat < 0 else model.mat_rgba[mat]
                rgba[:3] = (1 - self.strength) * rgba[:3] + self.strength * self.gray
        for tex in sorted(textures):
            sl = _texture_slice(model, tex)
            nch = int(model.tex_nchannel[tex])
            model.tex_data[sl] = gray_texture(model.tex_data[sl], nch, self.strength, self.gray, self.grain)
        for ctx in _render_contexts(sim):  # textures already on the renderer are stale: upload again
            if getattr(ctx, "gl_ctx", None) is not None:
                ctx.gl_ctx.make_current()
            for tex in sorted(textures):
                mujoco.mjr_uploadTexture(model, ctx.con, tex)


# --------------------------------------------------------------------------------------- illumination
#: Light colours at full strength. Cold: a clearly bluish light (bluer than overcast daylight); warm: a
#: yellowish, tungsten-like light (about 3000 K). The brightest channel is 1: a coloured filter in front of
#: the lamps, which takes light away and never adds it, so the scene also gets dimmer by the filter's luma
#: (cold 0.67, warm 0.76). Normalising the luma to 1 instead would keep the brightness, but then the
#: channels above 1 are clipped on the brightly lit kitchen table and its tint does not show.
COLD_TINT = (0.52, 0.68, 1.0)
WARM_TINT = (1.0, 0.72, 0.42)


def light_colour(tint: Iterable[float], strength: float) -> np.ndarray:
    """RGB gains of a light: white blended by ``strength`` towards ``tint``, scaled so the largest is 1."""
    c = 1.0 + strength * (np.asarray(tuple(tint), dtype=np.float64) - 1.0)
    c = np.clip(c, 0.0, None)
    if c.max() <= 0:
        raise ValueError(f"light colour {c} is black (tint {tuple(tint)}, strength {strength})")
    return c / c.max()


@dataclass(eq=False)
class Illumination(Perturbation):
    """Coloured illumination: the scene lit by a bluish (cold) or yellowish (warm) light.

    ``mode="lights"`` (default) multiplies the diffuse, ambient and specular colours of every light of the
    MuJoCo model and of the headlight by :func:`light_colour` at reset, so shading, highlights and every
    object's colour respond as under a real coloured lamp. ``mode="pixels"`` instead multiplies the
    rendered pixel values by the same per-channel gains (as MuJoCo's lighting applies them), for
    environments without a simulator; ``cameras`` then says which cameras (both by default, since light
    falls on the whole scene). ``strength`` blends white (0) to the full tint (1); above 1 it extrapolates.
    """

    tint: tuple[float, float, float] = COLD_TINT
    strength: float = 1.0
    mode: str = "lights"
    cameras: tuple[str, ...] = ("agentview", "wrist")
    name: str = "illumination"

    def __post_init__(self) -> None:
        if self.mode not in ("lights", "pixels"):
            raise ValueError(f"Illumination.mode must be 'lights' or 'pixels', got {self.mode!r}")
        if self.strength < 0:
            raise ValueError(f"Illumination.strength must be >= 0, got {self.strength}")
        self.tint = tuple(float(t) for t in self.tint)  # type: ignore[assignment]
        if len(self.tint) != 3:
            raise ValueError(f"Illumination.tint must be an RGB triple, got {self.tint}")
        light_colour(self.tint, self.strength)  # validates

    @property
    def gains(self) -> np.ndarray:
        return light_colour(self.tint, self.strength)

    def on_reset(self, env: Any, rng: np.random.Generator) -> None:
        if self.mode != "lights":
            return
        model = raw_model(_sim_of(env, self.name))
        gains = self.gains.astype(model.light_diffuse.dtype)
        if model.nlight == 0 and not model.vis.headlight.active:
            raise PerturbationError(f"{self.name}: the scene has no lights to colour")
        for arr in (model.light_diffuse, model.light_ambient, model.light_specular):
            arr *= gains[None, :]
        head = model.vis.headlight
        for arr in (head.diffuse, head.ambient, head.specular):
            arr *= gains

    def apply_images(self, images: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        if self.mode != "pixels":
            return images
        out = dict(images)
        gains = self.gains.astype(np.float32)
        for cam in self.cameras:
            if cam not in images:
                continue
            img = images[cam]
            _check_image(cam, img)
            out[cam] = _to_uint8(img.astype(np.float32) * gains)
        return out


# --------------------------------------------------------------------------------------- registry
def _cold(**kw) -> Illumination:
    return Illumination(tint=COLD_TINT, name="cold", **kw)


def _warm(**kw) -> Illumination:
    return Illumination(tint=WARM_TINT, name="warm", **kw)


_REGISTRY: Mapping[str, Callable[..., Perturbation]] = {
    "none": lambda **kw: NoPerturbation(),
    "smudge": Smudge,
    "defocus": Defocus,
    "gray_table": GrayTable,
    "cold": _cold,
    "warm": _warm,
}

#: Names accepted by :func:`get_perturbation`, clean first, in the order of the paper's robustness study.
PERTURBATIONS: tuple[str, ...] = tuple(_REGISTRY)


def get_perturbation(name: str, strength: float | None = None, **kwargs) -> Perturbation:
    """A new perturbation by name (see :data:`PERTURBATIONS`).

    ``strength`` is the perturbation's main parameter (see the module docstring for its meaning and
    default); ``None`` keeps the default. Other keyword arguments go to the class (for example
    ``cameras=("agentview", "wrist")`` for ``smudge`` or ``mode="pixels"`` for ``cold``). ``none`` takes
    no arguments.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown perturbation {name!r}; known: {', '.join(PERTURBATIONS)}")
    if name == "none":
        if kwargs:
            raise ValueError(f"perturbation 'none' takes no parameters, got {sorted(kwargs)}")
        return NoPerturbation()
    if strength is not None:
        kwargs["strength"] = float(strength)
    return _REGISTRY[name](**kwargs)
