"""Scene bench: bytes and generation time of a scene's plan against asking for each
mask by hand at today's defaults.

    python bench/scene.py [MANIFEST]     (default examples/studio.toml)

Rows:
- plan: the scene's members (deduplicated, depth from filter_z, only used channels,
  smallest format, filter-adapted as `stbn scene build` makes them) written as its
  layout; each member's generation time is listed under the table.
- by hand, defaults: one `stbn generate KIND` per pass and sample with every default
  (64x64x16, png16: 16-bit grey for scalars, 16-bit RGBA for vectors).
- by hand, tile x 64: the scene's tile with the reference's 64 frames, png16.
GPU bytes are the texels as uploaded (a 16-bit RGBA PNG is 8 bytes a texel); file bytes
are what lands on disk. Writes the "scene" section of bench/RESULTS.md.
"""
import argparse
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import peak_rss_mib, table, write_section  # noqa: E402

from stbn import scene  # noqa: E402
from stbn.generate import generate  # noqa: E402
from stbn.spec import request  # noqa: E402
from stbn.scene_output import build, member_values  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _files(folder):
    return [p for p in pathlib.Path(folder).iterdir() if p.name not in ("mask.json", "scene.json")]


def _folder_bytes(folder):
    return sum(p.stat().st_size for p in _files(folder))


def run_plan(plan, tmp):
    """(generation s, build s, file bytes, GPU bytes, files, per-member s) of the plan."""
    values, seconds, each = {}, 0.0, []
    for m in plan["members"]:
        t0 = time.perf_counter()
        generate(m["spec"], m["key"], tmp / m["key"])
        each.append((m, time.perf_counter() - t0))
        seconds += each[-1][1]
        print(f"  {m['spec']['kind']} {m['key'][:12]}: {each[-1][1]:.1f} s", flush=True)
        values[m["key"]] = member_values(tmp / m["key"], m)
    t0 = time.perf_counter()
    build(plan, tmp / "scene", lambda m: values[m["key"]])
    return (seconds, time.perf_counter() - t0, _folder_bytes(tmp / "scene"), plan["bytes"],
            len(_files(tmp / "scene")), each)


def run_by_hand(plan, size, tmp, label):
    """One default request per pass and sample (no sharing: each asked for by hand)."""
    seconds, files, gpu, count, nfiles = 0.0, 0, 0, 0, 0
    for p in plan["passes"]:
        for s in p["samples"]:
            m = next(x for x in plan["members"] if x["key"] == s["key"])
            raw = {k: v for k, v in m["spec"].items() if k in ("kind", "dim", "range")}
            raw["seed"] = s["seed"]
            if size is not None:
                raw["size"] = size
            spec, key = request(raw)
            folder = tmp / f"{label}-{p['name']}-{s['seed']}"
            t0 = time.perf_counter()
            generate(spec, key, folder)
            seconds += time.perf_counter() - t0
            files += _folder_bytes(folder)
            nfiles += len(_files(folder))
            channels = 1 if spec["kind"] == "scalar" else 4
            w, h, d = spec["size"]
            gpu += w * h * d * channels * 2
            count += 1
    return seconds, files, gpu, count, nfiles


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("manifest", nargs="?", default=str(ROOT / "examples" / "studio.toml"))
    args = parser.parse_args()
    plan = scene.plan(scene.parse(scene.load(args.manifest)), scene.local_images(pathlib.Path(args.manifest).parent))
    w, h = plan["tile"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        gen, write, files, gpu, nfiles, each = run_plan(plan, tmp)
        base = (gen, files, gpu)
        rows.append(["plan (" + ", ".join(sorted({t["format"] for t in plan["textures"]})) + f", {plan['layout']})",
                     len(plan["members"]), nfiles, f"{gen:.1f}", f"{write:.2f}",
                     files, gpu, "1.00", "1.00", "1.00"])
        print(" | ".join(map(str, rows[-1])), flush=True)
        for label, size in (("by hand, defaults (64x64x16 png16)", None),
                            (f"by hand, {w}x{h}x64 png16", [w, h, 64])):
            secs, fbytes, gbytes, count, nfiles = run_by_hand(plan, size, tmp, label.split(",")[1].strip()[:8])
            rows.append([label, count, nfiles, f"{secs:.1f}", "-", fbytes, gbytes,
                         f"{secs / base[0]:.2f}", f"{fbytes / base[1]:.2f}", f"{gbytes / base[2]:.2f}"])
            print(" | ".join(map(str, rows[-1])), flush=True)
    headers = ["case", "masks", "files", "generation s", "texture writing s", "file bytes",
               "GPU bytes", "time ratio", "file ratio", "GPU ratio"]
    passes = ", ".join(f"{p['name']} ({p['sampling']}, spp {p['spp']}, {p['depth']} frames)" for p in plan["passes"])
    body = (table(headers, rows) + "\n\n"
            f"Scene: `examples/{pathlib.Path(args.manifest).name}`, "
            f"tile {w}x{h}: {passes}. Ratios are against the plan row, in this one run. "
            f"Plan depth of the first pass: {plan['passes'][0]['why']['depth']}; the spec's "
            "default depth is 16, the reference's 64. "
            "The plan's members are filter-adapted (each pass's filters; vector members with "
            f"{scene.FILTERED_VECTOR_STEPS} swap steps); generation s of each: "
            + ", ".join(f"{m['spec']['kind']} ({', '.join(m['readers'])}) {t:.1f}" for m, t in each)
            + ". By-hand rows ask for "
            "every pass and sample separately, as a user without scenes would; their PNGs are "
            f"16-bit. Peak RSS {peak_rss_mib():.0f} MiB. Machine shared with other jobs: times are noisy.")
    write_section("scene", "Scenes: a plan against masks asked for by hand", body)


if __name__ == "__main__":
    main()
