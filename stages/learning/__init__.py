"""learning: what the neural stages (vae, animation) share: the trainer (logging, checkpoints, resume, determinism),
and how torch's OpenMP threads wait (`set_openmp_spin`, called before torch is imported)."""

import os

# Iterations an idle OpenMP thread spins before it sleeps (libgomp's default is 300,000). Measured on the demo's vae
# (2 cores, epoch seconds and decode ms): alone, 20,000 gives 7.1-7.6 s and 2.95 ms, the default 7.8-8.1 s and 3.4 ms,
# PASSIVE (no spin) 10.0 s and 6.9 ms; beside another busy process, 24 s, 28-38 s and 16 s.
OPENMP_SPINCOUNT = 20_000


def set_openmp_spin() -> None:
    """Give torch's OpenMP threads a short spin, unless the environment already sets how they wait (the test suite
    sets OMP_WAIT_POLICY=PASSIVE: its two workers share the cores). Only effective before torch is imported."""
    if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
        os.environ["GOMP_SPINCOUNT"] = str(OPENMP_SPINCOUNT)
