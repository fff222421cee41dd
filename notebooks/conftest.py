"""The notebooks run under nbmake in kernels started by this pytest process: figures are drawn
with the non-interactive Agg backend unless the caller chose a backend."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
