"""Before/after table of two runs of scripts/suite_json.py (markdown).

    python scripts/suite_diff.py BEFORE.json AFTER.json
"""

import json
import sys


def cell(j):
    if j["crashed"]:
        return f"crash ({j['crash_reason']}, {j['crash_t_s']:.2f} s)"
    return f"{j['pos_err_peak_m']:.3f} / {j['pos_err_rms_m']:.4f} / {j['thrust_cmd_std_n']:.3f}"


before = json.load(open(sys.argv[1]))
after = json.load(open(sys.argv[2]))
print("| scenario | controller | before: peak (m) / RMS (m) / thrust std (N) | after |")
print("|---|---|---|---|")
for name, entry in after.items():
    for arch, j in entry["results"].items():
        b = before.get(name, {}).get("results", {}).get(arch)
        print(f"| {name} | {arch} | {cell(b) if b else '(new)'} | {cell(j)} |")
