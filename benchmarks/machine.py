"""Print the `machine` block that every benchmark stores in its JSON (CPU, cores, versions, load, calibration).

The block and its two calibration figures (a fixed pure-Python loop in ns per
iteration; 100 chained 3x3 matrix products compiled to C by
`hopopt.compiled.compiled`, in ns per call, net of the call overhead) are
described in `hopopt.benchmarking`. The summary line goes to stderr, the
JSON to stdout.

    python benchmarks/machine.py [--json PATH]
"""

from __future__ import annotations

import sys

from hopopt.benchmarking import main

if __name__ == "__main__":
    sys.exit(main())
