"""Engine throughput: the quickstart scenario at 100, 1,000 and 10,000 tracks, and one track
of the same scenario in python-ins's feedback filter, side by side.

    python benchmarks/engine.py                      # all three sizes, full 650 s scenario
    python benchmarks/engine.py --quick              # 100 and 1,000 tracks of 256 s, aided from 64 s
    python benchmarks/engine.py --tracks 100,2000 --set scenario.duration_s=320
    python benchmarks/engine.py --set aiding.tercom=[] --no-pyins   # cost without TERCOM

A track-step is one IMU step of one track (the scenario has truth.f_b.shape[0] IMU steps;
the engine pads the run to whole TERCOM fix intervals, those padded steps are not counted).
Each size runs in a fresh subprocess, so its peak RSS (ru_maxrss: truth, map, compiled
program and run) is its own. There the program for the run's chunk shape is traced and
compiled on every device by one init and one block call per device (the "compile" column,
which so also holds one block's run, and the posterior bound's compile), which fills the
jit caches, so the timed `tanjax.run(..., keep_output=False)` that follows only executes
("compile in run": what JAX still spent compiling inside it, from `jax.monitoring`; "bound
s": one run of the bound, part of the run's time).
tanjax spreads the tracks over all local devices (both CPU cores here); python-ins runs
one track on one core. Wall clock is the figure; CPU time is printed with it because on a
loaded machine the wall clock mostly measures the other processes.

python-ins (pyins) has no TERCOM: its position fixes are the truth position plus white
noise, at the TERCOM fix times, so its per-track cost is a lower bound of what a TERCOM
system would cost there. See `_pyins_worker` for how it is set up. Figures are printed,
nothing is asserted. A duration that ends before the TERCOM window starts (250 s in the
quickstart) also needs `--set output.stats_window_s=[0,D]` (the run's summary window).
"""

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "quickstart.toml"
_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
# 256 s with terrain aiding from 64 s (the quickstart's starts at 250 s: a 256 s run would
# time the pipeline without it)
QUICK = dict(
    tracks="100,1000",
    overrides=["scenario.duration_s=256", "aiding.tercom=[[64.0, 256.0]]"],
)


def _peak_rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _setup(args):
    import tanjax

    config = tanjax.load_config(args.config, args.set)
    t0 = time.perf_counter()
    world = tanjax.simulate_truth(config)
    return config, world, time.perf_counter() - t0


def _tanjax_worker(args):
    """One size: AOT compile of its chunk shape, then the timed run."""
    import jax

    import tanjax
    from tanjax import engine

    config, world, t_truth = _setup(args)
    truth = world.truth
    n = args.n
    progs, shared, params = engine.compile_tracks(config, world)
    schedule = progs.schedule
    # The per-device shape `engine.run` will use: its programs are compiled on every device
    # (in parallel threads, as the run does) by one init and one block call each.
    devices = jax.devices()
    per_device = engine.tracks_per_device(config.monte_carlo.chunk_size, n, len(devices))
    chunk = per_device * len(devices)
    keys = engine.track_keys(config.monte_carlo.seed, 0, per_device)
    compiling = [0.0]  # seconds JAX spends tracing, lowering and compiling (any function)

    def listen(event, duration, **_):
        if event in _COMPILE_EVENTS:
            compiling[0] += duration

    def warm(d):
        k, s, p = jax.device_put((keys, shared, params), d)
        jax.block_until_ready(progs.block(progs.init(k, s, p), k, 0, s, p))

    jax.monitoring.register_event_duration_secs_listener(listen)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(len(devices)) as pool:
        list(pool.map(warm, devices))
    t_compile = time.perf_counter() - t0
    # the run's posterior bound (one recursion along the truth, whatever the track count):
    # compiled here with the programs, then timed alone, so "bound s" is its share of a run
    bound = lambda: jax.block_until_ready(engine.posterior_bound(shared, params, schedule, world.ground))
    t0 = time.perf_counter()
    bound()
    t_compile += time.perf_counter() - t0
    t0 = time.perf_counter()
    bound()
    t_bound = time.perf_counter() - t0
    best, cpu, compiling[0] = math.inf, math.inf, 0.0
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = tanjax.run(config, world, n_tracks=n, keep_output=False)
        best, cpu = min(best, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    steps = int(truth.f_b.shape[0])
    padded = schedule.n_blocks * schedule.outputs_per_block * schedule.epochs_per_output * schedule.epoch.imu_per_epoch
    return dict(
        n=n,
        steps=steps,
        dt=float(truth.dt),
        padded_steps=padded,
        chunk=chunk,
        n_chunks=math.ceil(n / chunk),
        devices=len(devices),
        platform=devices[0].platform,
        t_truth=t_truth,
        t_compile=t_compile,
        t_run=best,
        t_cpu=cpu,
        t_compile_in_run=compiling[0] / args.repeats,
        t_bound=t_bound,
        rss_mib=_peak_rss_mib(),
        n_converged=int(res.summary.n_converged),
        cep50_m=float(res.summary.cep50_m),
    )


def _pyins_worker(args):
    """One track of the same scenario in pyins's feedback filter (`run_feedback_filter`).

    - IMU: tanjax's errorless truth samples (means over [t_k, t_k+1]) as pyins "increment"
      readings (theta = w_ib dt, dv = f_b dt), corrupted by pyins's own sensor model
      (`inertial_sensor.Parameters.from_EstimationModel`: a turn-on bias drawn from the
      grade's 1-sigma, white noise of the grade's ARW / VRW), then pyins's coning / sculling
      preprocessing (`strapdown.compute_increments_from_imu`).
    - Filter: `EstimationModel`s with the same bias sigmas and noise densities (9 INS + 3
      gyro + 3 accel bias states; tanjax carries 17, with two GPS clock states); initial
      errors drawn from tanjax's [filter] sigmas and the same sigmas in P0; the covariance
      step every filter epoch (`time_step` = 1 / filter.rate_hz).
    - Odometer: pyins's `BodyVelocity` (3 rows: the odometer speed forward, zero lateral
      and vertical velocity) at every filter epoch in the odometer window, 1-sigma the
      filter's odometer sigma. tanjax's odometer update is the forward row alone.
    - Baro: pyins has no height-only measurement; `_Altitude` below (a `Measurement`
      subclass, pyins's extension point) is the down row of its `Position`, at every epoch
      in the baro window, height = truth + white noise of tanjax's filter baro sigma.
    - TERCOM: pyins's `Position` (N/E/D, like tanjax's fix with `tercom.height_fix`) at the
      TERCOM fix times, truth plus white noise of one map cell (1-sigma).
    The schedule (epochs, aiding masks, fix times) is tanjax's own `engine.shared_inputs`.
    """
    import numpy as np
    import pandas as pd
    from pyins import filters, inertial_sensor, measurements, sim, strapdown, transform
    from pyins.util import ACCEL_COLS, GYRO_COLS, LLA_COLS, TRAJECTORY_COLS

    from tanjax import engine

    class _Altitude(measurements.Measurement):
        """Altitude measurement: the down row of `pyins.measurements.Position`."""

        def __init__(self, data, sd):
            super().__init__(data[["alt"]])
            self.R = np.array([[sd**2]])

        def compute_matrices(self, t, pva, error_model):
            if t not in self.data.index:
                return None
            z = np.array([self.data.loc[t, "alt"] - pva["alt"]])  # down error = -(h_ins - h_meas)
            return z, error_model.position_error_jacobian(pva)[2:3], self.R

    config, world, t_truth = _setup(args)
    truth, terrain_map = world.truth, world.terrain_map
    rng = np.random.RandomState(args.seed)
    schedule = engine.make_schedule(config, truth, terrain_map)
    shared = engine.shared_inputs(config, truth, schedule)
    params = engine.build_params(config, terrain_map)
    imu_p, filt_p = config.imu.params(), params.filter
    T, imu_per_epoch, dt = truth.f_b.shape[0], schedule.epoch.imu_per_epoch, float(truth.dt)
    t = np.asarray(truth.time_s)
    lla = np.column_stack([np.rad2deg(np.asarray(truth.lat)), np.rad2deg(np.asarray(truth.lon)), np.asarray(truth.h)])
    v_ned, rph = np.asarray(truth.v_ned), np.rad2deg(np.asarray(truth.euler))
    trajectory = pd.DataFrame(np.hstack([lla, v_ned, rph]), index=pd.Index(t, name="time"), columns=TRAJECTORY_COLS)

    t0 = time.perf_counter()
    theta, dv = np.asarray(truth.w_ib) * dt, np.asarray(truth.f_b) * dt
    readings = np.hstack([np.vstack([theta[:1], theta]), np.vstack([dv[:1], dv])])  # first sample repeated
    imu = pd.DataFrame(readings, index=pd.Index(t, name="time"), columns=GYRO_COLS + ACCEL_COLS)
    gyro_model = inertial_sensor.EstimationModel(bias_sd=imu_p.gyro_bias, noise=imu_p.arw)
    accel_model = inertial_sensor.EstimationModel(bias_sd=imu_p.accel_bias, noise=imu_p.vrw)
    imu = inertial_sensor.apply_imu_parameters(
        imu,
        "increment",
        inertial_sensor.Parameters.from_EstimationModel(gyro_model, rng),
        inertial_sensor.Parameters.from_EstimationModel(accel_model, rng),
    )
    increments = strapdown.compute_increments_from_imu(imu, "increment")

    # Aiding times from the engine's own masks (padded epochs are masked off there).
    aids = shared.epochs.aids
    epoch_end = (np.arange(aids.odometer.size) + 1) * imu_per_epoch
    odo_idx = epoch_end[np.asarray(aids.odometer).ravel()]
    baro_idx = epoch_end[np.asarray(aids.baro).ravel()]
    block_imu = schedule.outputs_per_block * schedule.epochs_per_output * imu_per_epoch
    fix_idx = ((np.arange(schedule.n_blocks) + 1) * block_imu)[np.asarray(shared.fix_enabled)]
    speed = np.linalg.norm(v_ned[odo_idx], axis=1) + float(filt_p.odometer_sigma) * rng.randn(len(odo_idx))
    odo = pd.DataFrame({"VX": speed, "VY": 0.0, "VZ": 0.0}, index=t[odo_idx])
    baro_sd = float(filt_p.baro_sigma)
    baro = pd.DataFrame({"alt": lla[baro_idx, 2] + baro_sd * rng.randn(len(baro_idx))}, index=t[baro_idx])
    fix_sd = float(np.mean(np.asarray(terrain_map.spacing_m)))
    fixes = sim.generate_position_measurements(trajectory.iloc[fix_idx], fix_sd, rng)
    meas = [
        measurements.BodyVelocity(odo, float(filt_p.odometer_sigma)),
        _Altitude(baro, baro_sd),
        measurements.Position(fixes, fix_sd),
    ]
    sig = np.asarray(filt_p.init_sigma)  # tanjax's order: pos 0:3, vel 3:6, att 6:9
    pos_sd, vel_sd, level_sd, azimuth_sd = sig[0], sig[3], np.rad2deg(sig[6]), np.rad2deg(sig[8])
    pva0 = sim.perturb_pva(trajectory.iloc[0], sim.generate_pva_error(pos_sd, vel_sd, level_sd, azimuth_sd, rng))
    t_prep = time.perf_counter() - t0

    def run(n_steps):
        return filters.run_feedback_filter(
            pva0,
            pos_sd,
            vel_sd,
            level_sd,
            azimuth_sd,
            increments.iloc[:n_steps],
            gyro_model,
            accel_model,
            meas,
            time_step=schedule.epoch.dt_epoch,
        )

    # Numba JIT (first strapdown call in this process) and other one-time costs: a short
    # run twice, the difference is the warm-up.
    short = 5 * imu_per_epoch
    t0 = time.perf_counter()
    run(short)
    t_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(short)
    t_warm = time.perf_counter() - t0
    t_run = t_cpu = math.inf
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = run(T)
        t_run, t_cpu = min(t_run, time.perf_counter() - t0), min(t_cpu, time.process_time() - c0)

    est = result.trajectory
    err = transform.compute_lla_difference(est[LLA_COLS].values, trajectory.loc[est.index, LLA_COLS].values)
    w0, w1 = engine.stats_window(config, schedule)
    w1 = min(w1, float(t[-1]))
    window = (est.index >= w0) & (est.index <= w1)
    return dict(
        steps=T,
        t_truth=t_truth,
        t_prep=t_prep,
        t_jit=t_cold - t_warm,
        t_run=t_run,
        t_cpu=t_cpu,
        rss_mib=_peak_rss_mib(),
        n_odo=len(odo),
        n_baro=len(baro),
        n_fix=len(fixes),
        fix_times=[float(x) for x in t[fix_idx]],
        fix_sd=fix_sd,
        baro_sd=baro_sd,
        odo_sd=float(filt_p.odometer_sigma),
        time_step=schedule.epoch.dt_epoch,
        final_err_ned_m=[float(x) for x in err[-1]],
        window_s=[w0, w1],
        rms_err_ne_m=float(np.sqrt(np.mean(np.sum(err[window, :2] ** 2, axis=1)))) if window.any() else None,
        n_states=len(result.gyro.columns) + len(result.accel.columns) + 9,
        dt=dt,
    )


def _spawn(args, worker, n=None):
    """Run one worker in a fresh interpreter; its JSON result, with the mean 1-min load
    average sampled every 2 s while it ran."""
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--worker",
        worker,
        "--config",
        str(args.config),
        "--repeats",
        str(args.repeats),
        "--seed",
        str(args.seed),
    ]
    cmd += ["--n", str(n)] if n is not None else []
    for s in args.set:
        cmd += ["--set", s]
    env = dict(os.environ, TANJAX_COMPILE_CACHE="0")  # the compile column is a cold compile
    if worker == "pyins":  # one track on one core: no BLAS threads for its 15x15 matrices
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    loads, stop = [], threading.Event()

    def sample():
        while not stop.wait(2.0):
            loads.append(os.getloadavg()[0])

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout, stderr = proc.communicate()
    stop.set()
    sampler.join()
    if proc.returncode:
        sys.stderr.write(stderr)
        raise SystemExit(f"{worker} worker failed (exit {proc.returncode})")
    result = json.loads(stdout.strip().splitlines()[-1])
    result["load"] = sum(loads) / len(loads) if loads else os.getloadavg()[0]
    return result


def _whole_process(args, n):
    """`tanjax run CONFIG --tracks n` as a user runs it, twice, in a fresh compilation cache:
    the first run compiles and fills it, the second loads from it. -> [(wall s, CPU s)]."""
    import tempfile

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TANJAX_COMPILE_CACHE=str(Path(tmp) / "cache"))
        for i in range(2):
            cmd = [sys.executable, "-m", "tanjax.cli", "run", str(args.config), "--tracks", str(n), "--quiet"]
            cmd += ["--out", str(Path(tmp) / f"run{i}.h5")] + [x for s in args.set for x in ("--set", s)]
            before, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
            subprocess.run(cmd, cwd=REPO, env=env, check=True, stdout=subprocess.DEVNULL)
            wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
            runs.append((wall, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime))
    return runs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ap.add_argument("--tracks", help="comma-separated track counts (default 100,1000,10000)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override")
    ap.add_argument(
        "--quick",
        action="store_true",
        help=f"--tracks {QUICK['tracks']} --set {' '.join(QUICK['overrides'])} (later --set win)",
    )
    ap.add_argument(
        "--repeats", type=int, default=1, help="timed runs per size and of python-ins (the best is reported)"
    )
    ap.add_argument("--seed", type=int, default=0, help="python-ins noise seed")
    ap.add_argument("--no-pyins", action="store_true", help="skip the python-ins comparison")
    ap.add_argument(
        "--whole-process",
        action="store_true",
        help="also time `tanjax run CONFIG --tracks N` as whole processes, first and second run in a fresh cache",
    )
    ap.add_argument("--worker", choices=("tanjax", "pyins"), help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.config = args.config.resolve()
    if args.quick:
        args.set = QUICK["overrides"] + args.set
    if args.tracks is None:
        args.tracks = QUICK["tracks"] if args.quick else "100,1000,10000"

    if args.worker:
        result = (_tanjax_worker if args.worker == "tanjax" else _pyins_worker)(args)
        print(json.dumps(result))
        return

    sizes = [int(x) for x in args.tracks.split(",") if x.strip()]
    git = lambda *a: subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True).stdout.strip()
    dirty = git("status", "--porcelain", "--", "tanjax")
    print(
        f"tanjax at commit {git('rev-parse', '--short', 'HEAD') or '?'}"
        + (" with uncommitted changes in tanjax/" if dirty else "")
        + f"; load average at start {os.getloadavg()[0]:.1f}"
    )
    print(
        f"config {args.config.relative_to(REPO) if args.config.is_relative_to(REPO) else args.config}"
        + (f", overrides {' '.join(args.set)}" if args.set else "")
    )
    rows = []
    for n in sizes:
        r = _spawn(args, "tanjax", n)
        rows.append(r)
        print(f"  tanjax {n} tracks done: {r['t_run']:.1f} s run, {r['t_compile']:.1f} s compile", flush=True)
    whole = {n: _whole_process(args, n) for n in sizes} if args.whole_process else {}
    for n, runs in whole.items():
        print(f"  tanjax run {n} tracks, whole process: " + ", ".join(f"{w:.1f} s" for w, _ in runs), flush=True)
    py = None
    if not args.no_pyins:
        py = _spawn(args, "pyins")
        print(f"  python-ins 1 track done: {py['t_run']:.1f} s", flush=True)

    r0 = rows[0] if rows else py
    print(
        f"\nscenario: {r0['steps']} IMU steps ({r0['steps'] * r0['dt']:g} s at {1 / r0['dt']:g} Hz)"
        + (f"; the engine runs {rows[0]['padded_steps']} (padded to whole TERCOM fix intervals)" if rows else "")
    )
    if rows:
        print(
            f"tanjax: {rows[0]['devices']} {rows[0]['platform']} devices; run s: wall clock of tanjax.run; CPU s: its "
            "process CPU time (all threads; CPU ns: per track-step); load: mean 1-min load average while the size ran "
            "(the benchmark itself adds about 2)\n"
        )
        head = (
            "tracks",
            "ns/track-step",
            "CPU ns",
            "tracks/s",
            "compile s",
            "run s",
            "CPU s",
            "peak RSS MiB",
            "chunks",
            "load",
            "compile in run s",
            "bound s",
        )
        print("| " + " | ".join(head) + " |")
        print("|" + "|".join("---:" for _ in head) + "|")
        for r in rows:
            ns, cpu = (r[k] / (r["n"] * r["steps"]) * 1e9 for k in ("t_run", "t_cpu"))
            print(
                f"| {r['n']:,} | {ns:.0f} | {cpu:.0f} | {r['n'] / r['t_run']:.1f} | {r['t_compile']:.1f} "
                f"| {r['t_run']:.1f} | {r['t_cpu']:.1f} | {r['rss_mib']:.0f} | {r['n_chunks']} x {r['chunk']} "
                f"| {r['load']:.1f} | {r['t_compile_in_run']:.2f} | {r['t_bound']:.2f} |"
            )
        print(
            "(converged / CEP50: " + ", ".join(f"{r['n_converged']}/{r['n']} {r['cep50_m']:.1f} m" for r in rows) + ")"
        )
    if py:
        ns_py, cpu_py = (py[k] / py["steps"] * 1e9 for k in ("t_run", "t_cpu"))
        print(
            f"\npython-ins feedback filter, 1 track, 1 core ({py['n_states']} states; covariance step "
            f"{py['time_step']:g} s; {py['n_odo']} body-velocity, {py['n_baro']} altitude, {py['n_fix']} position "
            f"updates at t = {', '.join(f'{x:g}' for x in py['fix_times']) or '-'} s):"
        )
        print(
            f"  run {py['t_run']:.2f} s (CPU {py['t_cpu']:.2f} s) = {ns_py:,.0f} ns/track-step "
            f"(CPU {cpu_py:,.0f}) = {1 / py['t_run']:.4f} tracks/s; numba JIT / warm-up {py['t_jit']:.2f} s; "
            f"IMU errors + increments {py['t_prep']:.2f} s (not in the run); peak RSS {py['rss_mib']:.0f} MiB; "
            f"load {py['load']:.1f} (the benchmark itself adds about 1)"
        )
        print(
            f"  accuracy check: final N/E/D error {', '.join(f'{x:.1f}' for x in py['final_err_ned_m'])} m"
            + (
                f", horizontal RMS over {py['window_s'][0]:g}-{py['window_s'][1]:g} s {py['rms_err_ne_m']:.1f} m"
                if py["rms_err_ne_m"] is not None
                else ""
            )
        )
        print(
            "  its position fixes are truth + white noise (sd one map cell, "
            f"{py['fix_sd']:.1f} m) standing in for TERCOM: python-ins has no TERCOM, so this per-track cost is a "
            "lower bound of what a TERCOM system would cost there"
        )
        for r in rows:
            ns, cpu = (r[k] / (r["n"] * r["steps"]) * 1e9 for k in ("t_run", "t_cpu"))
            print(
                f"  tanjax/python-ins throughput per track at {r['n']:,} tracks: {ns_py / ns:,.0f}x wall clock "
                f"(tanjax on {r['devices']} cores, python-ins on 1); {cpu_py / cpu:,.0f}x per CPU second"
            )
    for n, runs in whole.items():
        print(
            f"\n`tanjax run {args.config.name} --tracks {n}` as whole processes (start-up, truth, compile or cache "
            "load, run, results file) in a fresh compilation cache: "
            + "; ".join(
                f"{what} {w:.1f} s wall, {c:.1f} s CPU"
                + (f" = {py['t_run'] * n / w:,.0f}x python-ins per track" if py else "")
                for what, (w, c) in zip(("first run", "second run"), runs)
            )
        )
    print(
        "\ntargets (issue 17): at 10,000 tracks at most 50 ns/track-step, 5 s compile, 3 GB peak RSS; "
        "`tanjax run` of 1,000 tracks as a whole process at least 1,000x python-ins per track on its first run "
        "and 2,000x on its second"
    )


if __name__ == "__main__":
    main()
