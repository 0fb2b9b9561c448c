"""Work bound bench: the spec's run-time estimate (stbn.spec.estimated_seconds, which
refuses specs above MAX_SECONDS) against the measured engine time, so that the rates it
uses stay honest. Writes the "limits" section of bench/RESULTS.md.

    python bench/limits.py
"""
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from results import peak_rss_mib, table, write_section  # noqa: E402

from stbn.generate import generate  # noqa: E402

from stbn.kinds import MAX_SECONDS, estimated_seconds  # noqa: E402
from stbn.spec import request  # noqa: E402

CASES = [
    {"size": [128, 128, 64]},
    {"size": [256, 256, 64]},
    {"size": [128, 128, 16], "sigma": 6},
    {"size": [64, 64, 16], "sigma": 0.7},
    {"kind": "unitvec", "dim": 3, "size": [64, 64, 16], "iterations": 500},
    {"kind": "unitvec", "dim": 2, "size": [32, 32, 16], "sigma_i": 8.4, "iterations": 500},
    {"kind": "vector", "dim": 2, "range": "signed", "size": [64, 64, 32], "sigma_i": 4,
     "iterations": 200},
]


def main():
    rows = []
    for raw in CASES:
        spec, key = request(dict(raw, format="npy"))
        estimate = estimated_seconds(spec)
        with tempfile.TemporaryDirectory() as tmp:
            rec = generate(spec, key, pathlib.Path(tmp) / "m")
        wall = rec["timings"]["engine_wall"]
        steps = rec["engine"].get("steps", "")
        label = " ".join(f"{k} {'x'.join(map(str, v)) if isinstance(v, list) else v}"
                         for k, v in raw.items())
        rows.append([label, f"{estimate:.1f}", f"{wall:.1f}", f"{estimate / wall:.1f}", str(steps)])
        print(" | ".join(rows[-1]), flush=True)
    body = (table(["spec", "estimate s", "engine s", "estimate / engine", "swap steps done"], rows)
            + f"\n\nSpecs estimated above {MAX_SECONDS} s are refused. The estimate counts "
            "every iteration; vector runs that converge early take less. "
            f"Peak RSS {peak_rss_mib():.0f} MiB. Machine shared with other jobs: times are noisy.")
    write_section("limits", "Work bound: estimated against measured engine time", body)


if __name__ == "__main__":
    main()
