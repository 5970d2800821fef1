"""Training objectives: VGS-IL frame order (with a goal and a target-rest term) and the
CoVGS-IL similarity across objects.

Per instance i of a frame t (features tracked to t + Delta and to the video's last frame T;
see :mod:`covgs_perception.learn.data`), with ``rho(e) = log(1 + ||e|| / s)``:

.. math::
    r_i = \\rho(e_i(t)) - \\rho(e_i(t+\\Delta)) \\quad \\text{(improvement of this transition)}

    g_i = \\log(1 + \\max(|e_i(T)| - m s, 0) / s)
    \\quad \\text{(the demonstration ends with the constraint satisfied)}

    q_i = \\log(1 + \\overline{|y_j(T) - y_j(t)|}_{j \\in target} / s_m)
    \\quad \\text{(the target rests while the tool is brought to it)}

Per instance the cost (the VGS-IL orderness of the instance's own demonstrated transition,
scored against the reversed one with the demonstrator's confidence alpha):

.. math::
    c_i = -\\alpha \\log\\sigma(r_i / \\tau) - (1 - \\alpha) \\log\\sigma(-r_i / \\tau)
          + \\lambda_g g_i + \\lambda_q q_i

and with the selection weights ``w = softmax(b)`` over the frame's instances the frame loss is
the free energy ``E_w[c] - T H(w)``, optimised through its minimiser (see :func:`order_loss`),
plus ``lambda_c (1 - cos(zbar_t, zbar_t'))`` where ``zbar = sum_i w_i z_i`` and t' a
neighbouring frame of the same video. Why each term:
the transition term is the VGS-IL orderness (the demonstrated transition, not its reverse);
on its own it rewards whatever pair moves fastest, so the goal term says *where* the errors
go (to zero at the end, which only the face / nail-top pair does on every demonstration);
neither distinguishes the tool from the target (psi's norm is symmetric in them), which the
rest term does; the consistency term keeps the selection from jumping between frames.

The log keeps the errors of distant pairs from dominating: a pair converging to zero shows a
steady relative decrease, a pair that only gets closer does not.

Similarity (on the clone, Algorithm 1): for frames of different objects i, j,
``L_sim = 1 - cos(zbar^i, zbar^j) + lambda_v * mean_d relu(1 - std_d(z))``; the second part
(the variance term of VICReg) keeps the instance embeddings of a frame apart, which is what
guards against the trivial solution of one vector for every graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from covgs_shared.task import ConstraintSpec

from covgs_perception.learn.graphs import instance_errors


@dataclass
class Signals:
    """Per-instance training signals of one frame (all (K,) float32 tensors)."""

    improve: torch.Tensor
    goal: torch.Tensor
    rest: torch.Tensor
    improve_end: torch.Tensor  # rho(e(t)) - rho(e(T)): the rest of the demo is an improvement
    still: torch.Tensor  # exp(-tool motion t -> T / s_m): the tool of a demonstration moves


def error_scale(spec: ConstraintSpec, size: tuple[int, int]) -> float:
    """The error magnitude that counts as "small": 2% of the image diagonal for pixel errors,
    a sine of 0.1 (about 6 degrees) for parallelism."""
    if spec.form == "parallel":
        return 0.1
    return 0.02 * float(np.hypot(*size))


def _neutral(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Untracked instances get the frame's median signal: no evidence either way."""
    if ok.all():
        return x
    fill = float(np.median(x[ok])) if ok.any() else 0.0
    return np.where(ok, x, fill)


def instance_signals(spec: ConstraintSpec, target_nodes: tuple[int, ...], inst: np.ndarray,
                     xy: np.ndarray, xy_next: np.ndarray, ok_next: np.ndarray,
                     xy_final: np.ndarray, ok_final: np.ndarray, size: tuple[int, int],
                     goal_margin: float = 1.0) -> Signals:
    """Signals r, g, q of the module doc. Shapes: inst (K, k); xy* (n, 2); ok* (n,) bool."""
    s = error_scale(spec, size)
    sm = 0.02 * float(np.hypot(*size))

    def rho(p: np.ndarray) -> np.ndarray:
        return np.log1p(np.linalg.norm(instance_errors(spec, p, inst), axis=-1) / s)

    r0 = rho(xy)
    okn = ok_next[inst].all(-1)
    okf = ok_final[inst].all(-1)
    improve = _neutral(r0 - rho(xy_next), okn)
    # below the margin an error counts as met: two coincident corners of the background are not
    # a better end state than a face resting a few pixels off the nail's centre
    e_final = np.linalg.norm(instance_errors(spec, xy_final, inst), axis=-1)
    goal = _neutral(np.log1p(np.maximum(e_final - goal_margin * s, 0.0) / s), okf)
    tg = list(target_nodes)
    move = np.linalg.norm(xy_final[inst[:, tg]] - xy[inst[:, tg]], axis=-1).mean(-1)
    rest = _neutral(np.log1p(move / sm), ok_final[inst[:, tg]].all(-1))
    improve_end = _neutral(r0 - rho(xy_final), okf)
    # the hammer is what the demonstrator moves: two coincident static corners have no error
    # and no motion, the face / nail-top pair a decreasing error and a moving tool node
    tl = list(groups_tool(inst.shape[1], tg))
    tmove = np.linalg.norm(xy_final[inst[:, tl]] - xy[inst[:, tl]], axis=-1).min(-1)
    still = _neutral(np.exp(-tmove / sm), ok_final[inst[:, tl]].all(-1))
    return Signals(*(torch.as_tensor(a, dtype=torch.float32)
                     for a in (improve, goal, rest, improve_end, still)))


def groups_tool(k: int, target_nodes: list[int]) -> tuple[int, ...]:
    """The tool's node indices of an instance of k nodes: the ones not in the target."""
    return tuple(i for i in range(k) if i not in target_nodes)


def informative(sig: Signals, tau: float) -> bool:
    """Whether a frame says anything about order: some instance improves by more than tau
    before the end. The still frames at the end of a demonstration do not (every instance
    keeps its error), and training on them only teaches ties."""
    return bool(len(sig.improve_end) and float(sig.improve_end.max()) > tau)


@dataclass
class OrderWeights:
    alpha: float = 0.997
    tau: float = 0.05
    goal: float = 1.0
    rest: float = 0.5
    temp: float = 0.1  # temperature T of the target distribution
    move: float = 1.0  # weight of the tool-must-move term


def instance_cost(sig: Signals, w: OrderWeights) -> torch.Tensor:
    """Per-instance cost ``c_i = o(r_i) + o(R_i) + lambda_g g_i + lambda_q q_i`` with the
    orderness ``o(r) = -alpha log sig(r / tau) - (1 - alpha) log sig(-r / tau)`` of the
    instance's own transition ``r_i`` (t -> t + Delta) and of the rest of the demonstration
    ``R_i = rho(e_i(t)) - rho(e_i(T))``. (K,) -> (K,)."""
    def orderness(r: torch.Tensor) -> torch.Tensor:
        return -(w.alpha * F.logsigmoid(r / w.tau) + (1 - w.alpha) * F.logsigmoid(-r / w.tau))

    return (orderness(sig.improve) + orderness(sig.improve_end) + w.goal * sig.goal
            + w.rest * sig.rest + w.move * sig.still)


def order_loss(b: torch.Tensor, sig: Signals, w: OrderWeights) -> dict[str, torch.Tensor]:
    """The frame-order objective of one frame for scores b (K,). -> terms (scalars).

    The quantity minimised is the free energy of the selection,
    ``E_w[c] - T H(w)`` with ``w = softmax(b)``, whose minimiser is ``q = softmax(-c / T)``.
    Its plain gradient ``w_i (c_i - E_w[c])`` vanishes for every instance the selector already
    ignores, so that a selector which settles early on, say, two coincident background corners
    (no motion, zero error) never sees the instance that is right. The loss used is therefore
    the cross-entropy ``-sum_i q_i log w_i`` (forward KL to the same minimiser, gradient
    ``w - q`` on every instance). ``expected`` (E_w[c]) is what is reported as the objective.
    """
    c = instance_cost(sig, w)
    q = torch.softmax(-c / w.temp, dim=0).detach()
    logp = torch.log_softmax(b, dim=0)
    p = logp.exp()
    ce = -(q * logp).sum()
    o_bar = (p * sig.improve).sum()
    order = -(w.alpha * F.logsigmoid(o_bar / w.tau) + (1 - w.alpha) * F.logsigmoid(-o_bar / w.tau))
    return {"order": order, "goal": (p * sig.goal).sum(), "rest": (p * sig.rest).sum(),
            "expected": (p * c).sum(), "total": ce}


def expected_embedding(b: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """zbar = sum_i softmax(b)_i z_i. (K,), (K, d) -> (d,)."""
    return (torch.softmax(b, dim=0)[:, None] * z).sum(0)


def consistency_loss(za: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
    return 1.0 - F.cosine_similarity(za, zb, dim=-1).mean()


def similarity_loss(zbars: torch.Tensor, objects: list[str], z_all: torch.Tensor,
                    var_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """CoVGS-IL similarity across objects with the anti-collapse variance term.

    Shapes: zbars (F, d) expected embeddings of F frames, objects[f] the frame's object,
    z_all (M, d) the instance embeddings of those frames.
    """
    obj = np.array(objects)
    cross = torch.as_tensor(obj[:, None] != obj[None, :])
    zn = F.normalize(zbars, dim=-1)
    cos = zn @ zn.T
    sim = cos[cross].mean() if bool(cross.any()) else zbars.new_zeros(())
    std = torch.sqrt(z_all.var(dim=0) + 1e-4)
    var = F.relu(1.0 - std).mean()
    return {"sim": 1.0 - sim, "var": var, "total": 1.0 - sim + var_weight * var}
