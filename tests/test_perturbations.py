"""Test-time visual perturbations: determinism, shapes, effect, and (LIBERO) the simulator-level ones."""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from mapvla.envs.perturbations import (
    COLD_TINT,
    LUMA,
    PERTURBATIONS,
    WARM_TINT,
    Defocus,
    GrayTable,
    Illumination,
    NoPerturbation,
    Perturbation,
    PerturbationError,
    Smudge,
    disk_kernel,
    get_perturbation,
    gray_texture,
    light_colour,
    table_geoms,
)

PIXEL_LEVEL = ("smudge", "defocus")


def scene_images(seed: int = 0, size: int = 64) -> dict[str, np.ndarray]:
    """A synthetic scene: smooth gradients, a few sharp-edged rectangles and noise (so blur shows)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    images = {}
    for k, cam in enumerate(("agentview", "wrist")):
        img = np.stack([80 + 100 * x, 60 + 120 * y, 120 + 60 * (x - y)], axis=-1)
        for _ in range(5):
            r0, c0 = rng.integers(0, size - 12, size=2)
            img[r0 : r0 + 10, c0 : c0 + 8] = rng.uniform(0, 255, size=3)
        img += rng.normal(0, 6 + k, size=img.shape)
        images[cam] = np.clip(img, 0, 255).astype(np.uint8)
    return images


def run_episode(p: Perturbation, images: dict[str, np.ndarray], seed: int, env=None) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    p.on_reset(env, rng)
    return p.apply_images(images, rng)


# ------------------------------------------------------------------------------------------ registry
def test_registry_names_and_types():
    assert PERTURBATIONS == ("none", "smudge", "defocus", "gray_table", "cold", "warm")
    for name in PERTURBATIONS:
        p = get_perturbation(name)
        assert isinstance(p, Perturbation)
        assert p.name == name
    assert get_perturbation("cold").tint == COLD_TINT
    assert get_perturbation("warm").tint == WARM_TINT
    assert get_perturbation("defocus", strength=4.0).strength == 4.0
    assert get_perturbation("smudge", cameras=("agentview", "wrist")).cameras == ("agentview", "wrist")


def test_registry_errors():
    with pytest.raises(ValueError, match="unknown perturbation 'fog'.*smudge"):
        get_perturbation("fog")
    with pytest.raises(ValueError, match="takes no parameters"):
        get_perturbation("none", cameras=("wrist",))
    with pytest.raises(ValueError, match="Smudge.strength"):
        get_perturbation("smudge", strength=1.5)
    with pytest.raises(ValueError, match="Defocus.kernel"):
        Defocus(kernel="box")
    with pytest.raises(ValueError, match="GrayTable.gray"):
        GrayTable(gray=2.0)
    with pytest.raises(ValueError, match="Illumination.mode"):
        Illumination(mode="shader")


def test_none_is_identity():
    images = scene_images()
    p = get_perturbation("none")
    assert isinstance(p, NoPerturbation)
    out = run_episode(p, images, seed=3, env=object())
    assert out.keys() == images.keys()
    for cam in images:
        np.testing.assert_array_equal(out[cam], images[cam])


# ------------------------------------------------------------------------------------------ image level
@pytest.mark.parametrize("name", [*PIXEL_LEVEL, "cold_pixels", "warm_pixels"])
def test_pixel_perturbations_deterministic_shape_dtype_effect(name):
    def make():
        if name.endswith("_pixels"):
            return get_perturbation(name.removesuffix("_pixels"), mode="pixels")
        return get_perturbation(name)

    images = scene_images()
    before = {k: v.copy() for k, v in images.items()}
    a = run_episode(make(), images, seed=11)
    b = run_episode(make(), images, seed=11)
    for cam in images:
        np.testing.assert_array_equal(images[cam], before[cam])  # input untouched
        assert a[cam].shape == images[cam].shape and a[cam].dtype == np.uint8
        np.testing.assert_array_equal(a[cam], b[cam])  # same seed, same result
    changed = [cam for cam in images if np.abs(a[cam].astype(int) - images[cam]).mean() > 1.0]
    assert "agentview" in changed


def test_smudge_pattern_per_episode():
    images = scene_images()
    p = Smudge()
    a = run_episode(p, images, seed=1)
    again = p.apply_images(images, np.random.default_rng(999))  # same episode: same dirt, whatever the rng
    np.testing.assert_array_equal(a["agentview"], again["agentview"])
    other = run_episode(p, images, seed=2)  # new episode, new seed: new dirt
    assert np.abs(other["agentview"].astype(int) - a["agentview"]).mean() > 1.0
    np.testing.assert_array_equal(a["wrist"], images["wrist"])  # default: the agentview lens only


def test_smudge_without_reset_uses_image_rng_and_is_soft():
    images = scene_images(size=96)
    a = Smudge().apply_images(images, np.random.default_rng(5))
    b = Smudge().apply_images(images, np.random.default_rng(5))
    np.testing.assert_array_equal(a["agentview"], b["agentview"])
    p = Smudge(cameras=("agentview", "wrist"))
    p.new_pattern(np.random.default_rng(0))
    alpha, colour = p._mask("agentview", 96, 96)
    assert 0.3 < alpha.max() <= p.strength + 1e-6
    assert 0.03 < (alpha > 0.2).mean() < 0.8  # covers part of the image, not all of it
    assert np.abs(np.diff(alpha, axis=1)).max() < 0.25  # soft edges: no jump between neighbours
    assert colour.min() >= 0 and colour.max() <= 255
    other, _ = p._mask("wrist", 96, 96)
    assert not np.allclose(alpha, other)  # each lens its own dirt


def test_smudge_strength_zero_is_identity():
    images = scene_images()
    out = run_episode(Smudge(strength=0.0), images, seed=0)
    np.testing.assert_array_equal(out["agentview"], images["agentview"])


def test_disk_kernel():
    for r in (0.5, 1.0, 2.5, 3.2, 5.0):
        k = disk_kernel(r)
        assert k.shape[0] == k.shape[1] and k.shape[0] % 2 == 1
        assert k.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(k, k.T)
        np.testing.assert_allclose(k, k[::-1, ::-1])
        assert k.shape[0] <= 2 * np.ceil(r) + 1
        # the kernel's mass is spread over about the disk's area
        assert 1.0 / k.max() == pytest.approx(np.pi * r * r, rel=0.35)
    assert disk_kernel(0).shape == (1, 1)


def test_defocus_blurs_and_keeps_flat_images():
    flat = {"agentview": np.full((32, 40, 3), 137, np.uint8)}
    np.testing.assert_array_equal(
        Defocus().apply_images(flat, np.random.default_rng(0))["agentview"], flat["agentview"]
    )
    images = scene_images()
    sharp = images["agentview"].astype(float)
    for kernel in ("disk", "gaussian"):
        blurred = Defocus(kernel=kernel).apply_images(images, np.random.default_rng(0))["agentview"].astype(float)
        # blur removes high-frequency energy: neighbour differences shrink
        assert np.abs(np.diff(blurred, axis=1)).mean() < 0.6 * np.abs(np.diff(sharp, axis=1)).mean()
        assert blurred.mean() == pytest.approx(sharp.mean(), abs=2.0)
    # the radius scales with the image width (defined at 128 px)
    assert Defocus(strength=2.5).psf(256).shape[0] > Defocus(strength=2.5).psf(128).shape[0]
    np.testing.assert_array_equal(
        Defocus(strength=0).apply_images(images, np.random.default_rng(0))["agentview"], images["agentview"]
    )


def test_bad_image_is_reported():
    with pytest.raises(ValueError, match="camera 'agentview'.*uint8"):
        Defocus().apply_images({"agentview": np.zeros((8, 8, 3), np.float32)}, np.random.default_rng(0))


def test_light_colour_tints_like_a_filter():
    for tint in (COLD_TINT, WARM_TINT):
        c = light_colour(tint, 1.0)
        assert c.max() == pytest.approx(1.0)  # takes light away, never adds it
        assert 0.5 < float(c @ LUMA) < 0.9
    cold, warm = light_colour(COLD_TINT, 1.0), light_colour(WARM_TINT, 1.0)
    assert cold[2] > cold[1] > cold[0]  # bluish
    assert warm[0] > warm[1] > warm[2]  # yellowish
    np.testing.assert_allclose(light_colour(COLD_TINT, 0.0), 1.0)
    half = light_colour(COLD_TINT, 0.5)
    assert cold[0] < half[0] < 1.0
    with pytest.raises(ValueError, match="black"):
        light_colour((0, 0, 0), 1.0)


def test_pixel_illumination_direction():
    gray = {"agentview": np.full((8, 8, 3), 128, np.uint8), "wrist": np.full((8, 8, 3), 128, np.uint8)}
    cold = Illumination(tint=COLD_TINT, mode="pixels").apply_images(gray, None)["wrist"][0, 0].astype(int)
    warm = Illumination(tint=WARM_TINT, mode="pixels").apply_images(gray, None)["agentview"][0, 0].astype(int)
    assert cold[2] > cold[0] + 20 and warm[0] > warm[2] + 40


# ------------------------------------------------------------------------------------------ simulator level
FAKE_SCENE = """
<mujoco>
  <asset>
    <texture name="wood" type="2d" builtin="checker" rgb1="0.7 0.45 0.2" rgb2="0.5 0.3 0.1"
             width="32" height="32"/>
    <texture name="paint" type="2d" builtin="flat" rgb1="0.9 0.1 0.1" width="8" height="8"/>
    <material name="table_mat" texture="wood"/>
    <material name="box_mat" texture="paint"/>
  </asset>
  <worldbody>
    <light name="l1" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3" pos="0 0 3"/>
    <light name="l2" diffuse="0.5 0.5 0.5" ambient="0.1 0.1 0.1" pos="1 0 3"/>
    <body name="table">
      <geom name="table_collision" type="box" size="0.4 0.4 0.4" group="0" rgba="0.5 0.5 0 1"/>
      <geom name="table_visual" type="box" size="0.4 0.4 0.4" group="1" material="table_mat"
            contype="0" conaffinity="0"/>
      <geom name="table_leg" type="cylinder" size="0.05 0.1" group="1" rgba="0.7 0.5 0.3 1"
            contype="0" conaffinity="0"/>
    </body>
    <body name="box" pos="0 0 0.5">
      <freejoint/>
      <geom name="box" type="box" size="0.05 0.05 0.05" material="box_mat" group="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def fake_env(xml: str = FAKE_SCENE):
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(xml)
    return SimpleNamespace(sim=SimpleNamespace(model=model), suite="fake", task_id=0), model, mujoco


def texture_pixels(model, mujoco, name: str) -> np.ndarray:
    tex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, name)
    n = model.tex_width[tex] * model.tex_height[tex] * model.tex_nchannel[tex]
    adr = model.tex_adr[tex]
    return model.tex_data[adr : adr + n].reshape(-1, model.tex_nchannel[tex]).copy()


def test_gray_table_changes_only_the_table_in_the_model():
    env, model, mujoco = fake_env()
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in table_geoms(model)]
    assert names == ["table_visual", "table_leg"]
    wood, paint = texture_pixels(model, mujoco, "wood"), texture_pixels(model, mujoco, "paint")
    collision_rgba = model.geom_rgba[0].copy()
    GrayTable().on_reset(env, np.random.default_rng(0))
    new_wood = texture_pixels(model, mujoco, "wood").astype(int)
    assert np.all(new_wood[:, 0] == new_wood[:, 1]) and np.all(new_wood[:, 1] == new_wood[:, 2])  # gray
    assert new_wood[:, :3].mean() == pytest.approx(127.5, abs=2)  # around the gray level
    lum = wood[:, :3] @ LUMA
    assert np.ptp(new_wood[:, 0]) == pytest.approx(np.ptp(lum), abs=2)  # the grain is kept
    np.testing.assert_array_equal(texture_pixels(model, mujoco, "paint"), paint)  # other objects untouched
    np.testing.assert_allclose(model.geom_rgba[2, :3], 0.5)  # the untextured leg turned gray too
    np.testing.assert_array_equal(model.geom_rgba[0], collision_rgba)


def test_gray_table_strength_and_determinism():
    results = []
    for _ in range(2):
        env, model, mujoco = fake_env()
        GrayTable(strength=0.5).on_reset(env, np.random.default_rng(0))
        results.append(texture_pixels(model, mujoco, "wood"))
    np.testing.assert_array_equal(results[0], results[1])
    env, model, mujoco = fake_env()
    wood = texture_pixels(model, mujoco, "wood")
    GrayTable(strength=0.0).on_reset(env, np.random.default_rng(0))
    np.testing.assert_array_equal(texture_pixels(model, mujoco, "wood"), wood)
    px = gray_texture(np.array([200, 100, 0, 255], np.uint8), 4, strength=1.0, gray=0.5, grain=1.0)
    np.testing.assert_array_equal(px, [128, 128, 128, 255])  # alpha kept


def test_gray_table_without_table_or_simulator():
    env, _, _ = fake_env(FAKE_SCENE.replace('body name="table"', 'body name="shelf"'))
    with pytest.raises(PerturbationError, match="no table in the scene of fake task 0"):
        GrayTable().on_reset(env, np.random.default_rng(0))
    with pytest.raises(PerturbationError, match="needs an environment with a simulator"):
        GrayTable().on_reset(object(), np.random.default_rng(0))


@pytest.mark.parametrize("name", ["cold", "warm"])
def test_illumination_colours_every_light(name):
    env, model, _ = fake_env()
    diffuse, ambient, specular = (
        model.light_diffuse.copy(),
        model.light_ambient.copy(),
        model.light_specular.copy(),
    )
    head = model.vis.headlight.diffuse.copy()
    p = get_perturbation(name)
    images = scene_images()
    assert p.apply_images(images, None) is images  # the lights do the work, not the pixels
    p.on_reset(env, np.random.default_rng(0))
    gains = light_colour(p.tint, 1.0)
    np.testing.assert_allclose(model.light_diffuse, diffuse * gains, rtol=1e-6)
    np.testing.assert_allclose(model.light_ambient, ambient * gains, rtol=1e-6)
    np.testing.assert_allclose(model.light_specular, specular * gains, rtol=1e-6)
    np.testing.assert_allclose(model.vis.headlight.diffuse, head * gains, rtol=1e-6)


# ------------------------------------------------------------------------------------------ LIBERO
@pytest.fixture(scope="module")
def libero_env():
    pytest.importorskip("libero")
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv, LiberoUnavailableError

    with pytest.MonkeyPatch.context() as mp:
        if os.environ.get("CUDA_VISIBLE_DEVICES") == "":  # robosuite's EGL set-up cannot parse an empty list
            mp.setenv("MUJOCO_EGL_DEVICE_ID", os.environ.get("MUJOCO_EGL_DEVICE_ID", "0"))
        try:
            env = LiberoEnv(LiberoConfig(task_id=2, image_size=96))  # a kitchen scene: quick to build
        except LiberoUnavailableError as e:  # pragma: no cover - depends on the machine
            pytest.skip(str(e))
        yield env
        env.close()


def _reset(env, perturbation, init_state=0):
    env.perturbation = perturbation
    return env.reset(init_state=init_state, seed=7).images


@pytest.mark.libero
def test_libero_gray_table_changes_the_table_pixels_only(libero_env):
    import mujoco

    env = libero_env
    clean = _reset(env, None)["agentview"].astype(int)
    size = env.config.image_size
    seg = env.sim.render(width=size, height=size, camera_name="agentview", segmentation=True)[::-1, ::-1]
    table = (seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 1], table_geoms(env.sim.model._model))
    assert 0.2 < table.mean() < 0.9  # the table fills a good part of the view
    gray = _reset(env, GrayTable())["agentview"].astype(int)
    diff = np.abs(gray - clean).mean(axis=-1)
    assert diff[table].mean() > 15  # the table changed colour ...
    assert np.ptp(gray[table], axis=-1).mean() < 6  # ... to gray (channels equal up to lighting)
    assert np.ptp(clean[table], axis=-1).mean() > 20  # (it was a coloured wood before)
    # the table and its 1-pixel border (segmentation and colour edges may differ by a pixel)
    near = table.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(table, (dy, dx), axis=(0, 1))
    assert (diff[~near] > 8).mean() < 0.01  # ... and the rest of the scene did not
    assert diff[~near].mean() < 0.5
    # the next episode starts from a freshly built model: no gray leaks into a clean reset
    again = _reset(env, None)["agentview"].astype(int)
    assert np.abs(again - clean).mean() < 0.5


@pytest.mark.libero
def test_libero_lights_colour_the_scene_and_do_not_accumulate(libero_env):
    env = libero_env
    clean = _reset(env, None)["agentview"].astype(float)
    base = env.sim.model._model.light_diffuse.copy()
    head = env.sim.model._model.vis.headlight.diffuse.copy()
    cold, warm = get_perturbation("cold"), get_perturbation("warm")
    first = _reset(env, cold)["agentview"].astype(float)
    np.testing.assert_allclose(env.sim.model._model.light_diffuse, base * cold.gains, rtol=1e-5)
    second = _reset(env, cold)["agentview"].astype(float)  # not base * gains**2: the model was rebuilt
    np.testing.assert_allclose(env.sim.model._model.light_diffuse, base * cold.gains, rtol=1e-5)
    np.testing.assert_array_equal(first, second)
    assert (first[..., 2] - first[..., 0]).mean() - (clean[..., 2] - clean[..., 0]).mean() > 6  # bluer
    warmer = _reset(env, warm)["agentview"].astype(float)
    np.testing.assert_allclose(env.sim.model._model.light_diffuse, base * warm.gains, rtol=1e-5)
    np.testing.assert_allclose(env.sim.model._model.vis.headlight.diffuse, head * warm.gains, rtol=1e-5)
    assert (warmer[..., 0] - warmer[..., 2]).mean() - (clean[..., 0] - clean[..., 2]).mean() > 6  # yellower
