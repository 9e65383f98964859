"""Fly every scenario of the given directories with all three controllers; write one JSON file.

    python scripts/suite_json.py OUT.json configs/scenarios configs/scenarios/edge

Used to keep the before/after table of the adaptive layer (docs/ADAPTIVE_EDGES.md).
"""

import json
import sys
import time

from pmrac_mav.cli import compare_suite

out = {}
t0 = time.time()
for d in sys.argv[2:]:
    for name, entry in compare_suite(d).items():
        out[name] = entry
        r = entry["results"]
        print(name, " ".join(f"{a}:{'X' if j['crashed'] else round(j['pos_err_peak_m'], 3)}" for a, j in r.items()),
              flush=True)
json.dump(out, open(sys.argv[1], "w"))
print(f"{time.time() - t0:.0f} s")
