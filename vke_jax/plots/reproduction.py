"""The reproduction's figures, equivalent to the thesis' Figures 3-22 (return Figures)."""

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from .._constants import ESTIMATE_NAMES, UNITS
from ..estimators import truth_of


def _finish(fig: Figure) -> Figure:
    fig.tight_layout()
    return fig


def plot_inputs(traj) -> Figure:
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
    return _finish(fig)


def plot_states(traj) -> Figure:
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
    return _finish(fig)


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


def plot_path(traj) -> Figure:
    """Thesis Figure 5: the car's path on the plane."""
    xy = vehicle_path(traj)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(xy[:, 0], xy[:, 1], "k")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title("Path of the vehicle (thesis Fig. 5)")
    return _finish(fig)


def plot_velocity_estimates(traj, estimates) -> Figure:
    """Thesis Figure 6: velocity estimates (the kinematic one) against the truth.

    Args:
        traj: the trajectory. estimates: [(estimator, (T, 7) estimate)] (vx, vy are used;
            the estimator gives the colour and label).
    """
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, np.asarray(traj.states[:, i]), "k", label="true")
        for est, estimate in estimates:
            ax.plot(t, np.asarray(estimate[:, i]), color=est.color, ls="--", label=est.label)
        ax.set_ylabel(f"{ESTIMATE_NAMES[i]} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("time [s]")
    names = " and ".join(est.label for est, _ in estimates)
    axes[0].set_title(f"{names[:1].upper() + names[1:]} estimator (thesis Fig. 6)")
    return _finish(fig)


def plot_estimates(traj, truth, runs: Sequence[tuple], names, title) -> Figure:
    """True vs estimated quantities with +-2 sigma bands (thesis Figs. 7-22).

    Args:
        traj: the trajectory (its times). truth: (T, 7) true [vx, vy, r, Fxf, Fyf, Fxr, Fyr].
        runs: [(estimator, estimate (T, 7), std (T, 7))] (the estimator gives the colour
            and label).
        names: which of `ESTIMATE_NAMES` to plot. title: the figure's title.
    """
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.2 * len(names)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        j = ESTIMATE_NAMES.index(name)
        ax.plot(t, np.asarray(truth[:, j]), "k", lw=1.5, label="true")
        for est, estimate, std in runs:
            y, s = np.asarray(estimate[:, j]), np.asarray(std[:, j])
            ax.plot(t, y, ls="--", color=est.color, lw=1, label=est.label)
            ax.fill_between(t, y - 2 * s, y + 2 * s, color=est.color, alpha=0.15, lw=0)
        lo, hi = np.nanmin(truth[:, j]), np.nanmax(truth[:, j])
        pad = 0.5 * (hi - lo) + 1e-3 * max(abs(lo), abs(hi), 1.0)
        ax.set_ylim(lo - pad, hi + pad)  # bands of 1e3 would hide the curves otherwise
        ax.set_ylabel(f"{name} [{UNITS[name]}]")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="best")
    np.atleast_1d(axes)[0].set_title(title)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    return _finish(fig)


def reproduction_figures(rep, estimators=None) -> dict[str, Figure]:
    """All reproduction figures for seed 0 of each offset: {file name: Figure}.

    Figure 6 shows the estimators without a design model (the kinematic one); the state
    and force figures show the estimators that report the forces and did not diverge at
    seed 0 of that offset.

    Args:
        rep: a `Reproduction`. estimators: the estimators to draw (default: all of `rep`).
    """
    traj = rep.traj
    truth = truth_of(traj)
    estimators = rep.estimators if estimators is None else estimators
    figures = {
        "fig03_inputs.png": plot_inputs(traj),
        "fig04_true_states.png": plot_states(traj),
        "fig05_path.png": plot_path(traj),
    }
    formula = [(est, rep.runs[est.name].estimate[0, 0]) for est in estimators if est.model is None]
    if formula:
        figures["fig06_kinematic.png"] = plot_velocity_estimates(traj, formula)
    with_forces = [est for est in estimators if "Fxf" in est.reported]
    for i, e in enumerate(np.asarray(rep.offsets)):
        runs = [
            (est, rep.runs[est.name].estimate[i, 0], rep.runs[est.name].std[i, 0])
            for est in with_forces
            if not bool(rep.runs[est.name].diverged[i, 0])
        ]
        tag = f"e{e:g}".replace(".", "p")
        figures[f"fig_states_{tag}.png"] = plot_estimates(
            traj, truth, runs, ("vx", "vy", "r"),
            f"States, e = {e:g} (thesis Figs. 7/8, 11/12, 15/16, 19/20), seed 0",
        )  # fmt: skip
        figures[f"fig_forces_{tag}.png"] = plot_estimates(
            traj, truth, runs, ("Fxf", "Fyf", "Fxr", "Fyr"),
            f"Tire forces, e = {e:g} (thesis Figs. 9/10, 13/14, 17/18, 21/22), seed 0",
        )  # fmt: skip
    return figures
