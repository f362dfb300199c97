"""A frame's IMU window, the 200 Hz stream linearly interpolated at the window's times, compiled by numba
(`cache=True`): one loop over the 8 x 6 values in place of six `np.interp` calls, whose per-call overhead costs more
than the arithmetic (envs.simulation.Simulation._imu_window).

Each value is np.interp's on its column (numpy/_core/src/multiarray/compiled_base.c, arr_interp): the sample at or
before the time by the same search result on strictly increasing times, the same special cases (outside the stream
its end value, on a sample time that sample, a NaN time NaN) and the same IEEE operations in the same order
(slope = (f1 - f0) / (t1 - t0), slope * (t - t0) + f0, retried from the right end on a NaN); numba compiles without
fast-math, so no product is fused into an FMA (tests/test_simulation.py compares it with np.interp).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def interp_columns(ts: np.ndarray, bt: np.ndarray, samples: np.ndarray, out: np.ndarray) -> None:
    """out[i, c] = np.interp(ts[i], bt, samples[:, c]) for the times ts (m,) [s] of a stream of samples (n, k) at the
    strictly increasing times bt (n,) [s], n >= 1; out (m, k) is written in its own dtype (float32: the window's)."""
    n = bt.shape[0]
    if n == 0:
        raise ValueError("interp_columns: no samples")
    for i in range(ts.shape[0]):
        x = ts[i]
        j = 0  # the last sample at or before x (bt[j] <= x < bt[j + 1]); -1 before the first, n after the last
        if math.isnan(x):
            j = -2
        elif x < bt[0]:
            j = -1
        elif x > bt[n - 1]:
            j = n
        else:
            lo, hi = 0, n
            while lo < hi:
                mid = lo + ((hi - lo) >> 1)
                if x >= bt[mid]:
                    lo = mid + 1
                else:
                    hi = mid
            j = lo - 1
        for c in range(samples.shape[1]):
            if n == 1:  # np.interp's one-sample case: that sample everywhere, a NaN time included
                r = samples[0, c]
            elif j == -2:
                r = x
            elif j == -1:
                r = samples[0, c]
            elif j == n:
                r = samples[n - 1, c]
            elif j == n - 1 or bt[j] == x:
                r = samples[j, c]
            else:
                slope = (samples[j + 1, c] - samples[j, c]) / (bt[j + 1] - bt[j])
                r = slope * (x - bt[j]) + samples[j, c]
                if math.isnan(r):
                    r = slope * (x - bt[j + 1]) + samples[j + 1, c]
                    if math.isnan(r) and samples[j, c] == samples[j + 1, c]:
                        r = samples[j, c]
            out[i, c] = r
