"""`stbn analyze --plot DIR`: the PNGs exist, are real images with content, nothing
temporary is left, and a missing matplotlib is one line with exit code 2."""
import numpy as np
import OpenImageIO as oiio
import pytest

from stbn import plots


def read_png(path):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        return inp.read_image("uint8")
    finally:
        inp.close()


def check_png(path, min_size=(300, 300)):
    img = read_png(path)
    assert img.shape[0] >= min_size[1] and img.shape[1] >= min_size[0]
    assert img.std() > 10          # drawn, not blank


def test_scalar_mask_figures(cli, tmp_path):
    mask = tmp_path / "m"
    assert cli("generate", "scalar", "--size", "24x16x8", "--format", "npy", "-o", mask, "-q").returncode == 0
    r = cli("analyze", mask, "--plot", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["mask.png", "temporal_error.png"]      # no temporary files left
    for n in names:
        check_png(tmp_path / "fig" / n)
    assert "no checkpoints" in r.stderr


def test_vector_mask_figures_per_component_and_against_time(cli, tmp_path):
    mask = tmp_path / "v"
    r = cli("generate", "unitvec", "--dim", "2", "--size", "16x16x4", "--iterations", "40",
            "--format", "png16", "--report", "-o", mask, "-q")
    assert r.returncode == 0, r.stderr
    r = cli("analyze", mask, "--plot", tmp_path / "fig", "--filter-xy", "box:3")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["error_vs_time.png", "mask_c0.png", "mask_c1.png", "temporal_error.png"]
    for n in names:
        check_png(tmp_path / "fig" / n)


def test_missing_matplotlib_is_one_line_exit_2(cli, tmp_path):
    blocker = tmp_path / "block" / "matplotlib"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('blocked for the test')\n")
    mask = tmp_path / "m"
    assert cli("generate", "white", "--size", "8x8x2", "--format", "npy", "-o", mask, "-q").returncode == 0
    r = cli("analyze", mask, "--plot", tmp_path / "fig", env={"PYTHONPATH": str(tmp_path / "block")})
    assert r.returncode == 2
    assert r.stderr == "stbn: error: --plot needs matplotlib: pip install 'stbn[plot]'\n"
    assert not (tmp_path / "fig").exists()


def test_plot_dir_that_is_a_file_is_refused(cli, tmp_path):
    (tmp_path / "f").write_text("x")
    mask = tmp_path / "m"
    assert cli("generate", "white", "--size", "8x8x2", "--format", "npy", "-o", mask, "-q").returncode == 0
    r = cli("analyze", mask, "--plot", tmp_path / "f")
    assert r.returncode == 2 and "exists and is not a folder" in r.stderr


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 1, 7), (2, 5, 1)])
def test_tiny_and_thin_volumes_plot(shape, tmp_path):
    v = np.random.default_rng(0).random(shape)
    path = plots.mask_figure(v, "tiny", tmp_path / "t.png")
    assert read_png(path).shape[0] > 100


def test_threshold_points_take_the_lowest_tenth():
    frame = np.arange(100.0).reshape(10, 10)[::-1]
    ys, xs = plots.threshold_points(frame)
    assert sorted(frame[ys, xs]) == list(range(10))


def test_a_foreign_npy_mask_plots_without_mask_json(cli, tmp_path):
    np.save(tmp_path / "v.npy", np.random.default_rng(2).random((4, 8, 8, 2)))
    r = cli("analyze", tmp_path / "v.npy", "--plot", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["mask_c0.png", "mask_c1.png", "temporal_error.png"]
