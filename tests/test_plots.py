"""`stbn analyze --plot DIR`: the PNGs exist, are real images with content, nothing
temporary is left, and a missing matplotlib is one line with exit code 2."""
import warnings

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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_foreign_npy_mask_plots_without_mask_json(cli, tmp_path):
    np.save(tmp_path / "v.npy", np.random.default_rng(2).random((4, 8, 8, 2)))
    r = cli("analyze", tmp_path / "v.npy", "--plot", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["mask_c0.png", "mask_c1.png", "temporal_error.png"]


def _capture(monkeypatch):
    """The figures plots.save writes (it still writes them)."""
    figs = []
    save = plots.save
    monkeypatch.setattr(plots, "save", lambda fig, path: figs.append(fig) or save(fig, path))
    return figs


def test_threshold_panel_draws_one_pixel_per_point(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from stbn import analysis
    figs = _capture(monkeypatch)
    volume = analysis.white_noise((128, 128, 2), seed=1)
    plots.mask_figure(volume, "t", tmp_path / "mask.png")
    panel = figs[0].axes[1].get_images()[0].get_array()
    assert panel.shape == (128, 128) and int((panel == 0).sum()) == round(0.1 * 128 * 128)
    ys, xs = plots.threshold_points(volume[0])
    assert (panel[ys, xs] == 0).all()
    # the radial spectrum and the histogram panels
    titles = [a.get_title() for a in figs[0].axes]
    assert any("radial" in t for t in titles) and any("histogram" in t for t in titles)


def test_radial_spectrum_of_white_is_flat_and_of_blue_rises(tmp_path):
    from stbn import analysis
    from stbn.generate import generate
    from stbn.spec import request
    f, ring = plots.radial_spectrum(analysis.white_noise((64, 64, 16), seed=2))
    assert f[0] > 0 and abs(ring.mean() - 1) < 0.1 and 0.6 < ring[len(ring) // 4] < 1.4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [len(x) for x in plots.radial_spectrum(np.zeros((3, 1, 1)))] == [0, 0]   # DC only
    generate(*request({"size": [32, 32, 4], "format": "npy"}), tmp_path / "b")
    f, ring = plots.radial_spectrum(np.load(tmp_path / "b" / "mask.npy"))
    assert ring[f < 0.1].mean() < 0.2 < 1 < ring[(f > 0.3) & (f < 0.5)].mean()


def test_log_axes_label_values_below_two_hundredths(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    figs = _capture(monkeypatch)
    curve = np.geomspace(8e-2, 1.2e-2, 64)
    plots.curves_figure({"a": curve}, tmp_path / "c.png", "t")
    ax = figs[0].axes[0]
    figs[0].canvas.draw()
    assert ax.get_ylim()[0] <= 1e-2
    labelled = [t.get_loc() for t in ax.yaxis.get_major_ticks() + ax.yaxis.get_minor_ticks()
                if t.label1.get_text() and ax.get_ylim()[0] <= t.get_loc() <= ax.get_ylim()[1]]
    assert min(labelled) <= 1.2e-2 and len(labelled) >= 3


def test_error_against_time_axes_have_no_offset(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    figs = _capture(monkeypatch)
    points = [{"seconds": 0.1 * i, "energy": 0.6614660 + 1e-8 * i, "fast_error_last": 0.6614660 + 1e-8 * i}
              for i in range(5)]
    plots.checkpoints_figure(points, 0.0, tmp_path / "e.png", "t")
    figs[0].canvas.draw()
    for ax in figs[0].axes:
        assert ax.yaxis.get_major_formatter().get_offset() == ""
