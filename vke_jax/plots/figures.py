"""Figures (matplotlib, Agg backend); a layer on top of the core, never imported by it."""

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .._constants import ESTIMATE_NAMES  # noqa: E402
from ..evaluation.metrics import normalised_friction_curve  # noqa: E402

UNITS = {"vx": "m/s", "vy": "m/s", "r": "rad/s", "Fxf": "N", "Fyf": "N", "Fxr": "N", "Fyr": "N"}
COLORS = {"ls": "tab:orange", "nd": "tab:blue", "nd_thesis": "tab:gray", "kinematic": "tab:green"}
LABELS = {"ls": "LS EKF", "nd": "ND EKF", "nd_thesis": "ND EKF (thesis: plain, Q=0)",
          "kinematic": "kinematic"}  # fmt: skip


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_inputs(traj, path):
    """Thesis Figure 3: steer angle, brake torque and friction scale over time."""
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for ax, y, label in zip(
        axes, [traj.inputs[:, 0], traj.inputs[:, 1], traj.lam],
        ["delta [rad]", "Tb [N m]", "lambda [-]"], strict=True,
    ):  # fmt: skip
        ax.plot(t, np.asarray(y), "k")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("Inputs and road friction (thesis Fig. 3)")
    return _save(fig, path)


def plot_states(traj, path):
    """Thesis Figure 4: true vx, vy, r, omega_f, omega_r."""
    t = np.asarray(traj.ts)
    labels = ["vx [m/s]", "vy [m/s]", "r [rad/s]", "omega_f [rad/s]", "omega_r [rad/s]"]
    fig, axes = plt.subplots(5, 1, figsize=(7, 9), sharex=True)
    for i, (ax, label) in enumerate(zip(axes, labels, strict=True)):
        ax.plot(t, np.asarray(traj.states[:, i]), "k")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("True states (thesis Fig. 4)")
    return _save(fig, path)


def vehicle_path(traj) -> np.ndarray:
    """(T, 2) position of the CG on the plane [m], integrating vx, vy, r (trapezoid)."""
    t = np.asarray(traj.ts)
    vx, vy, r = (np.asarray(traj.states[:, i]) for i in range(3))
    dt = np.diff(t)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * dt)])
    X_dot = vx * np.cos(psi) - vy * np.sin(psi)
    Y_dot = vx * np.sin(psi) + vy * np.cos(psi)
    X = np.concatenate([[0.0], np.cumsum(0.5 * (X_dot[1:] + X_dot[:-1]) * dt)])
    Y = np.concatenate([[0.0], np.cumsum(0.5 * (Y_dot[1:] + Y_dot[:-1]) * dt)])
    return np.column_stack([X, Y])


def plot_path(traj, path):
    """Thesis Figure 5: the car's path on the plane."""
    xy = vehicle_path(traj)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(xy[:, 0], xy[:, 1], "k")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title("Path of the vehicle (thesis Fig. 5)")
    return _save(fig, path)


def plot_kinematic(traj, estimate, path):
    """Thesis Figure 6: kinematic (zero-slip) estimate of vx, vy against the truth."""
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, np.asarray(traj.states[:, i]), "k", label="true")
        ax.plot(t, np.asarray(estimate[:, i]), color=COLORS["kinematic"], ls="--",
                label="kinematic")  # fmt: skip
        ax.set_ylabel(f"{ESTIMATE_NAMES[i]} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("Kinematic estimator (thesis Fig. 6)")
    return _save(fig, path)


def plot_estimates(traj, truth, runs: dict, names, title, path):
    """True vs estimated quantities with +-2 sigma bands (thesis Figs. 7-22).

    Args:
        truth: (T, 7) true [vx, vy, r, Fxf, Fyf, Fxr, Fyr].
        runs: {estimator: (estimate (T, 7), std (T, 7))}.
        names: which of ESTIMATE_NAMES to plot.
    """
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.2 * len(names)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        j = ESTIMATE_NAMES.index(name)
        ax.plot(t, np.asarray(truth[:, j]), "k", lw=1.5, label="true")
        for est_name, (est, std) in runs.items():
            y, s = np.asarray(est[:, j]), np.asarray(std[:, j])
            color = COLORS.get(est_name, None)
            ax.plot(t, y, ls="--", color=color, lw=1, label=LABELS.get(est_name, est_name))
            ax.fill_between(t, y - 2 * s, y + 2 * s, color=color, alpha=0.15, lw=0)
        lo, hi = np.nanmin(truth[:, j]), np.nanmax(truth[:, j])
        pad = 0.5 * (hi - lo) + 1e-3 * max(abs(lo), abs(hi), 1.0)
        ax.set_ylim(lo - pad, hi + pad)  # bands of 1e3 would hide the curves otherwise
        ax.set_ylabel(f"{name} [{UNITS[name]}]")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="best")
    np.atleast_1d(axes)[0].set_title(title)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    return _save(fig, path)


def reproduction_figures(rep, truth, out_dir) -> list[str]:
    """All reproduction figures for seed 0 of each offset; returns the file paths."""
    os.makedirs(out_dir, exist_ok=True)
    traj = rep.traj
    paths = [
        plot_inputs(traj, os.path.join(out_dir, "fig03_inputs.png")),
        plot_states(traj, os.path.join(out_dir, "fig04_true_states.png")),
        plot_path(traj, os.path.join(out_dir, "fig05_path.png")),
        plot_kinematic(traj, rep.estimate["kinematic"][0, 0],
                       os.path.join(out_dir, "fig06_kinematic.png")),
    ]  # fmt: skip
    for i, e in enumerate(np.asarray(rep.offsets)):
        runs = {k: (rep.estimate[k][i, 0], rep.std[k][i, 0]) for k in ("ls", "nd")}
        tag = f"e{e:g}".replace(".", "p")
        paths.append(plot_estimates(
            traj, truth, runs, ("vx", "vy", "r"),
            f"States, e = {e:g} (thesis Figs. 7/8, 11/12, 15/16, 19/20), seed 0",
            os.path.join(out_dir, f"fig_states_{tag}.png"),
        ))  # fmt: skip
        paths.append(plot_estimates(
            traj, truth, runs, ("Fxf", "Fyf", "Fxr", "Fyr"),
            f"Tire forces, e = {e:g} (thesis Figs. 9/10, 13/14, 17/18, 21/22), seed 0",
            os.path.join(out_dir, f"fig_forces_{tag}.png"),
        ))  # fmt: skip
    return paths


def plot_friction_curves(tires: dict, path, s_max: float = 0.3):
    """Normalised Burckhardt curves mu(s) / max(mu) on [0, s_max], one line per label.

    Args:
        tires: {label: BurckhardtParams}. path: PNG to write. s_max: largest slip [-].
    """
    s = np.linspace(0.0, s_max, 301)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for label, tire in tires.items():
        ax.plot(s, np.asarray(normalised_friction_curve(s, tire)), label=label)
    ax.set_xlabel("resultant slip s [-]")
    ax.set_ylabel("mu(s) / max mu")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_lambda(ts, lam_true, estimates: dict, path):
    """Lambda estimates against the true friction scale over time.

    Args:
        ts: (T,) [s]. lam_true: (T,) [-]. estimates: {label: (T,) lambda estimate}.
        path: PNG to write.
    """
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(np.asarray(ts), np.asarray(lam_true), "k", lw=2, label="true")
    for label, lam in estimates.items():
        ax.plot(np.asarray(ts), np.asarray(lam), label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("lambda [-]")
    ax.set_ylim(0.0, 1.6)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)
