"""`stbn evaluate`: the denoiser pipeline's parts, and the commands end to end with
STBN measured below white."""
import re

import numpy as np
import pytest

from stbn import evaluate as ev


def test_blur_keeps_the_mean_and_wraps():
    img = np.zeros((16, 12))
    img[0, 0] = 1.0
    out = ev.gaussian_blur(img, 1.5)
    assert out.sum() == pytest.approx(1.0)
    assert out[-1, 0] == pytest.approx(out[1, 0]) and out[0, -1] == pytest.approx(out[0, 1])
    assert ev.gaussian_blur(img, 0) is img


def test_moving_camera_slides_the_mask_over_the_scene():
    mask = np.arange(2 * 4 * 8, dtype=float).reshape(2, 4, 8)
    assert np.array_equal(ev.mask_in_scene(mask, (8, 16), 3, False), np.tile(mask[1], (2, 2)))
    moved = ev.mask_in_scene(mask, (8, 16), 3, True)
    dx, dy = 3 * ev.MOTION[0], 3 * ev.MOTION[1]
    assert moved[0, 0] == mask[1, dy % 4, dx % 8]


def test_an_exact_estimate_has_no_error_on_either_camera():
    ref = np.random.default_rng(1).random((8, 8))
    mask = np.zeros((4, 4, 4))
    for moving in (False, True):
        assert np.all(ev.error_curve(lambda m: ref, ref, mask, 5, moving) < 1e-12)


def test_dither_is_unbiased_over_a_full_mask():
    """Over frames in which each pixel sees every rank once, a flat grey dithers to its
    own value (to within one rank)."""
    d = 16
    t, y, x = np.mgrid[0:d, 0:4, 0:4]
    mask = ((t + 5 * y + 3 * x) % d) / d
    grey = np.full((4, 4, 3), 0.3)
    mean = np.mean([(grey > ev.mask_in_scene(mask, (4, 4), z, False)[..., None]) for z in range(d)], axis=0)
    assert np.all(np.abs(mean - 0.3) <= 1 / d)


def test_cosine_directions_and_ao_reference_are_sane():
    u = np.linspace(0, 0.999, 50)
    d = ev.cosine_directions(u, u[::-1])
    assert np.allclose(np.linalg.norm(d, axis=-1), 1) and np.all(d[..., 2] > 0)
    hf = ev.height_field((16, 24))
    ref = ev.ao_reference(hf, strata=4)
    assert ref.shape == (16, 24) and 0 <= ref.min() and ref.max() <= 1 and ref.min() < ref.max()
    flat = ev.ao_reference(np.zeros((8, 8)), strata=4)
    assert np.all(flat == 1.0)                    # nothing occludes a plane


def _rows(stdout, camera):
    block = stdout.split(camera, 1)[1]
    rows = {}
    for line in block.splitlines()[2:]:
        m = re.match(r"  (.+?)\s{2,}((?:\S+\s+)+\S+)$", line)
        if not m:
            break
        rows[m.group(1)] = [float(x) for x in m.group(2).split()]
    return rows


@pytest.mark.slow
def test_evaluate_dither_stbn_below_white(cli, tmp_path):
    r = cli("evaluate", "dither", "--quick", "--plot", tmp_path / "p")    # 32x32x16, 32 frames
    assert r.returncode == 0, r.stderr
    assert "mask 32x32x16" in r.stderr and "32 frames" in r.stdout.splitlines()[0]
    assert "skipped" not in r.stderr, r.stderr
    for camera in ("still camera", "moving camera"):
        rows = _rows(r.stdout, camera)
        assert set(rows) >= {"white", "bn2d", "bn2d-golden", "stbn", "stbn filter-adapted"}
        assert rows["stbn"][-1] < 0.5 * rows["white"][-1]
    assert {"dither_moving.png", "dither_still.png", "dither_reference.png",
            "dither_stbn_frame1.png", "dither_stbn_moving_frame32.png"} <= {p.name for p in (tmp_path / "p").iterdir()}


@pytest.mark.slow
def test_evaluate_ao_stbn_below_white(cli, tmp_path):
    r = cli("evaluate", "ao", "--size", "16x16x8", "--frames", "24", "--time-budget", "0.5",
            "--plot", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    names = ["white", "bn2d-2-masks", "bn2d-golden-2-masks", "stbn-scalar-2-masks", "stbn-cosine",
             "stbn-cosine-filter-adapted"]
    check_images(tmp_path / "p", r.stderr, "ao", names, 24, (64, 64), "L")
    rows = _rows(r.stdout, "still camera")
    assert rows["stbn cosine"][-1] < 0.8 * rows["white"][-1]
    assert "stbn cosine filter-adapted" in rows and "skipped" not in r.stderr, r.stderr
    # what it will take up front, then each mask and curve as it goes
    lines = r.stderr.splitlines()
    assert any(line.startswith("making 9 masks: about ") for line in lines)
    assert "  mask 9/9 stbn cosine filter-adapted (about" in r.stderr
    assert any(line.startswith("  curve 12/12 stbn cosine filter-adapted, moving: ") and
               line.endswith("about 0 s left") for line in lines)


@pytest.mark.slow
def test_evaluate_bad_input_is_one_line(cli, tmp_path):
    for args, text in (((tmp_path / "none.png",), "is not a file"),
                       (("--size", "0x4x4"), "--size: must be an integer"),
                       (("--size", "8x8x4x2"), "--size: must be WxHxD (a 3-D mask), got 8x8x4x2"),
                       (("--size", "8x8x"), "--size: must be WxHxD"),
                       (("--frames", "0"), "--frames: must be"),
                       (("--quick", "--size", "8x8x4"), "--quick: sets --size 32x32x16 and --frames 32; "
                                                        "give it or --size, not both"),
                       (("--quick", "--frames", "8"), "give it or --frames, not both"),
                       (("--quick=1",), "--quick: ignored explicit argument")):
        r = cli("evaluate", "dither", *args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and text in r.stderr, r.stderr
    r = cli("evaluate", "dither", "--size", "1024x1024x1")
    assert r.returncode == 2 and "smaller than the mask" in r.stderr


@pytest.mark.slow
def test_evaluate_dither_takes_an_image_file(cli, tmp_path):
    import OpenImageIO as oiio
    y, x = np.mgrid[0:40, 0:48]
    img = np.stack([x / 48, y / 40, 0.5 + 0 * x], axis=-1).astype(np.float32)
    out = oiio.ImageOutput.create(str(tmp_path / "ramp.png"))
    out.open(str(tmp_path / "ramp.png"), oiio.ImageSpec(48, 40, 3, "uint8"))
    out.write_image((img * 255).astype(np.uint8))
    out.close()
    r = cli("evaluate", "dither", tmp_path / "ramp.png", "--size", "8x8x4", "--frames", "6",
            "--plot", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    assert "24x16 px" in r.stderr            # halved, cropped to whole mask tiles
    assert set(_rows(r.stdout, "moving camera")) >= {"white", "bn2d", "bn2d-golden", "stbn"}
    check_images(tmp_path / "p", r.stderr, "dither", ["white", "bn2d", "bn2d-golden", "stbn",
                                                      "stbn-filter-adapted"], 6, (24, 16), "RGB")


def check_images(folder, stderr, scene, names, frames, size, mode):
    """--plot also wrote the images its curves compare, named on stderr: the reference,
    each mask's frame 1 and its filtered last frame on both cameras; linear 8-bit PNGs
    of the scene's size that Pillow reads, with no colour chunks, and no temporary
    file left."""
    from PIL import Image
    images = [f"{scene}_reference.png"] + [f"{scene}_{n}_{what}.png" for n in names for what in
                                           ("frame1", f"still_frame{frames}", f"moving_frame{frames}")]
    assert sorted(p.name for p in folder.iterdir()) == sorted(images + [f"{scene}_still.png",
                                                                        f"{scene}_moving.png"])
    told = [line for line in stderr.splitlines() if line.startswith("wrote ")]
    assert len(told) == 2 and sorted(n for line in told for n in line.split(": ", 1)[1].split(", ")) == sorted(images)
    for name in images:
        with Image.open(folder / name) as im:
            assert (im.format, im.size, im.mode) == ("PNG", size, mode), name
            assert not {"srgb", "gamma", "chromaticity", "icc_profile"} & set(im.info), name
            pixels = np.asarray(im)
        if name.endswith("frame1.png"):          # one sample a pixel: on or off
            assert set(np.unique(pixels)) <= {0, 255}, name
    with Image.open(folder / f"{scene}_reference.png") as im:
        assert np.ptp(np.asarray(im)) > 0
