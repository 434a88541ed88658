"""Speed and tracking quality of the PyBullet harness; prints one JSON line.

    .venv/bin/python benchmarks/sim.py [--seconds 4] [--envs 16]

- realtime_factor_single: simulated seconds per wall-clock second, one environment, 1 kHz
  physics with the full impedance controller in the loop (the default of SimEnv: the
  pytorch-kinematics chain and the control law in one compiled call a step).
- realtime_factor_single_numpy (baseline): the same with the numpy evaluation of the chain and
  the numpy law; single_speedup_vs_numpy the ratio; realtime_factor_single_torch with
  pytorch-kinematics called every step. *_vs_compiled_max_state_diff: the largest difference of
  the recorded TCP states from the default's.
- posture_ik_ms_compiled / _numpy: one inverse kinematics of the null-space posture a track
  solves (13 seeds), compiled and in numpy; posture_ik_max_diff their joints' largest difference.
- realtime_factor_batch_one_process: aggregate over --envs environments stepped together in
  this process with one batched pytorch-kinematics call per control step
  (tptorch.sim.track_batch); realtime_factor_batch_one_process_numpy: the same with the batched
  numpy evaluation of the chain.
- realtime_factor_batch: the batched numpy run split over --processes worker processes (default
  one per core), each stepping its share of the environments together with one batched
  kinematics call per control step; aggregate simulated seconds per wall-clock second, from a
  common start to the last finish. One process is bound by PyBullet's own stepping
  (realtime_factor_physics_only), so the batch scales with cores, not with batching alone.
- realtime_factor_physics_only: PyBullet's own cost per 1 ms step for one environment (step,
  joint-state read, inverse dynamics), the ceiling for any controller on this machine.
The null-space posture (one IK per reference) is solved before the clock starts.
- tracking errors of the single run (RMS/max TCP position in m, RMS orientation in rad) on a
  reference that sweeps the workspace and turns the hand.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tptorch.sim import SimEnv, top_hand_orientation, track_batch  # noqa: E402


def sweep_reference(seconds: float, rate: float, phase: float = 0.0) -> np.ndarray:
    """A smooth loop through the workspace: 10 cm circle + 6 cm up/down, ±0.3 rad of yaw."""
    t = np.arange(int(seconds * rate) + 1) / rate
    ramp = np.minimum(1.0, t / 0.5)  # start at rest
    w = 2 * np.pi / 4.0  # 4 s per loop: ~0.16 m/s, like the demonstrations
    pos = np.stack(
        [0.45 + 0.10 * ramp * np.sin(w * t + phase) , 0.10 * ramp * (1 - np.cos(w * t + phase)) - 0.1 * ramp * (1 - np.cos(phase)), 0.30 + 0.06 * ramp * np.sin(0.5 * w * t)],
        axis=1,
    )
    pos[:, 0] -= 0.10 * ramp * np.sin(phase)
    yaw = 0.3 * ramp * np.sin(0.5 * w * t)
    quat = np.stack([top_hand_orientation(y) for y in yaw])
    grip = np.full((t.size, 1), 0.08)
    return np.concatenate([pos, quat, grip], axis=1)


def start_state(ref0: np.ndarray) -> np.ndarray:
    return ref0.copy()


def _batch_worker(args) -> tuple[float, float, float]:
    """One process's share of the batch: (simulated seconds, start, end) on the shared clock."""
    n, seconds, offset, barrier = args
    import torch

    torch.set_num_threads(1)
    envs = [SimEnv() for _ in range(n)]
    refs = [sweep_reference(seconds, envs[0].reference_rate_hz, phase=0.2 * (offset + b)) for b in range(n)]
    for e, r in zip(envs, refs):
        e.reset(robot_state=r[0])
    postures = np.stack([e.inverse_kinematics(r[-1, :3], r[-1, 3:7]) for e, r in zip(envs, refs)])
    barrier.wait()
    t = time.time()
    track_batch(envs, refs, kinematics="numpy", posture=postures)
    end = time.time()
    for e in envs:
        e.close()
    return n * seconds, t, end


def _batch_processes(n_envs: int, seconds: float, processes: int) -> float:
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    manager = ctx.Manager()
    barrier = manager.Barrier(processes)
    shares = [n_envs // processes + (1 if i < n_envs % processes else 0) for i in range(processes)]
    offsets = np.cumsum([0] + shares[:-1])
    with ctx.Pool(processes) as pool:
        out = pool.map(_batch_worker, [(n, seconds, int(o), barrier) for n, o in zip(shares, offsets)])
    manager.shutdown()
    simulated = sum(o[0] for o in out)
    return simulated / (max(o[2] for o in out) - min(o[1] for o in out))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--processes", type=int, default=os.cpu_count() or 1, help="worker processes of the split batch run")
    args = ap.parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    out: dict = {"seconds": args.seconds, "envs": args.envs, "cpu_count": os.cpu_count()}

    env = SimEnv()
    ref = sweep_reference(args.seconds, env.reference_rate_hz)
    env.reset(robot_state=ref[0])
    posture = env.inverse_kinematics(ref[-1, :3], ref[-1, 3:7])  # one-off, not per step
    t = time.perf_counter()
    res = env.track(ref, posture=posture)
    wall = time.perf_counter() - t
    out["realtime_factor_single"] = round(args.seconds / wall, 2)
    out["tracking_rms_position_m"] = round(res.rms_position_error, 5)
    out["tracking_max_position_m"] = round(float(res.position_error.max()), 5)
    out["tracking_rms_orientation_rad"] = round(res.rms_orientation_error, 5)

    for backend in ("numpy", "torch"):
        env_b = SimEnv(kinematics=backend)
        env_b.reset(robot_state=ref[0])
        t = time.perf_counter()
        res_b = env_b.track(ref, posture=posture)
        out[f"realtime_factor_single_{backend}"] = round(args.seconds / (time.perf_counter() - t), 2)
        out[f"single_{backend}_vs_compiled_max_state_diff"] = float(np.abs(res_b.achieved - res.achieved).max())
        if backend == "numpy":
            out["single_speedup_vs_numpy"] = round(out["realtime_factor_single"] / out["realtime_factor_single_numpy"], 2)
            # The null-space posture of a track (posture="auto"): inverse kinematics from 13 seeds
            # near the current joints, compiled (the default) and in numpy.
            goal, near = ref[-1], env_b.joint_positions()[:7]
            for name, e in (("compiled", env), ("numpy", env_b)):
                t = time.perf_counter()
                q_ik = e.inverse_kinematics(goal[:3], goal[3:7], seed=near, near=near)
                out[f"posture_ik_ms_{name}"] = round(1000 * (time.perf_counter() - t), 1)
                out.setdefault("posture_ik", []).append(q_ik)
            out["posture_ik_max_diff"] = float(np.abs(out["posture_ik"][0] - out.pop("posture_ik")[1]).max())
        env_b.close()
    env.close()

    # Floor set by PyBullet alone: stepSimulation + joint-state read + inverse dynamics + torque
    # write, no kinematics and no control law (arm held by PyBullet's velocity motors).
    import pybullet as pb

    env_f = SimEnv()
    env_f.reset()
    cid = env_f._client._client
    pb.setJointMotorControlArray(env_f.robot_id, list(range(7)), pb.VELOCITY_CONTROL, forces=[200.0] * 7, physicsClientId=cid)
    n = int(args.seconds / env_f.dt)
    t = time.perf_counter()
    for _ in range(n):
        st = pb.getJointStates(env_f.robot_id, [0, 1, 2, 3, 4, 5, 6, 9, 10], physicsClientId=cid)
        pb.calculateInverseDynamics(env_f.robot_id, [s[0] for s in st], [s[1] for s in st], [0.0] * 9, physicsClientId=cid)
        pb.stepSimulation(physicsClientId=cid)
    out["realtime_factor_physics_only"] = round(args.seconds / (time.perf_counter() - t), 2)
    env_f.close()

    envs = [SimEnv() for _ in range(args.envs)]
    refs = [sweep_reference(args.seconds, envs[0].reference_rate_hz, phase=0.2 * b) for b in range(args.envs)]
    for e, r in zip(envs, refs):
        e.reset(robot_state=r[0])
    postures = [e.inverse_kinematics(r[-1, :3], r[-1, 3:7]) for e, r in zip(envs, refs)]  # one-off, not per step
    for name, backend in (("realtime_factor_batch_one_process", "torch"),
                          ("realtime_factor_batch_one_process_numpy", "numpy")):
        for e, r in zip(envs, refs):
            e.reset(robot_state=r[0])
        t = time.perf_counter()
        results = track_batch(envs, refs, kinematics=backend, posture=np.stack(postures))
        wall = time.perf_counter() - t
        out[name] = round(args.envs * args.seconds / wall, 2)
        out[name.replace("realtime_factor", "tracking_rms_position_m")] = round(float(np.sqrt(np.mean([r.rms_position_error**2 for r in results]))), 5)
    for e in envs:
        e.close()
    out["processes"] = args.processes
    out["realtime_factor_batch"] = round(_batch_processes(args.envs, args.seconds, args.processes), 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
