#!/usr/bin/env python3
"""Thin wrapper: the MAVLink benchmark lives in :mod:`pmrac_mav.runtime.benchmark`.

Usage:  python scripts/mavlink_latency.py [SCENARIO] [--duration S] [--realtime] [--json]
"""

import sys

from pmrac_mav.runtime.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
