"""Fixed-interval Rauch-Tung-Striebel smoothing of the ESKF's error state, stochastic clone
included (DESIGN.md §5; Rauch, Tung & Striebel 1965; Särkkä, *Bayesian Filtering and
Smoothing*, 2013, §8.2).

The smoother runs at the filter's knots: the steps with a measurement or a clone, plus the
initial state (knot 0). Between knots j and j + 1 the augmented error `a = [δx, δp_c, δθ_c]`
(24) evolves linearly, `a⁻_{j+1} = A_j a⁺_j + w`, with `A_j = Φ_j J` where `Φ_j` is the
product of the per-step transitions (`eskf.run(..., smoother=True)` accumulates it) and `J`
the clone map when knot j cloned (else I). The clone makes the measurement at j + 1 depend on
the state at j, yet `a` stays Markov: the augmented chain is exactly the filter's model, and
its RTS recursion is the exact Gaussian smoother of a linear model (tested against the batch
solution). Backwards from the last knot (`m = 0`, `Pˢ = P⁺`):

    e_{j+1} = d_{j+1} + R_{j+1}⁻¹ m_{j+1}     (in the predicted state's error coordinates)
    G_j     = P⁺_j A_jᵀ (P⁻_{j+1})⁻¹          (a Cholesky solve)
    m_j     = G_j e_{j+1}
    Pˢ_j    = P⁺_j + G_j (R_{j+1}⁻¹ Pˢ_{j+1} R_{j+1}⁻ᵀ - P⁻_{j+1}) G_jᵀ

where `d_{j+1} = x̂⁺ ⊖ x̂⁻` is the filter's correction at knot j + 1 and `R_{j+1}` its reset
Jacobian (`error_state.reset_jacobian`: the filter's `P⁺` is `R P R ᵀ` of the posterior in
the predicted coordinates, so the smoothed error and covariance at j + 1 are taken back there
first). The smoothed state is `x̂⁺_j ⊕ m_j`. A state the filter knows exactly (gravity, whose
initial sigma is 0 and which has no process noise) has an all-zero row in `P⁻`; it is
excluded from the solve (its diagonal set to 1; its gain column is then exactly 0). As in the
filter, the linearisation is first order in the corrections.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from msjax.filters.error_state import DIM, FilterState, clone_map, reset_jacobian, symmetrize
from msjax.filters.eskf import RunOutputs
from msjax.filters.state import ERROR_DIM, NominalState, boxminus, boxplus
from msjax.geometry import quaternion


class Smoothed(NamedTuple):
    """The smoothed states at the knots (knot 0 is the initial state).

    Attributes:
        states: `NominalState` with a leading (K + 1,) axis.
        covariance: (K + 1, 24, 24) of the augmented error state.
        pose_covariance: (K + 1, 6, 6) of `[δp, δθ]`.
        filtered: the filter's `NominalState` at the same knots (after the updates).
    """

    states: NominalState
    covariance: Float[Array, "k 24 24"]
    pose_covariance: Float[Array, "k 6 6"]
    filtered: NominalState


def rts(
    filtered_covariance: Float[Array, "k d d"],
    predicted_covariance: Float[Array, "k1 d d"],
    transition: Float[Array, "k1 d d"],
    correction: Float[Array, "k1 d"],
    reset: Float[Array, "k1 d d"] | None = None,
) -> tuple[Float[Array, "k d"], Float[Array, "k d d"]]:
    """The RTS backward pass in error coordinates (module note).

    Args:
        filtered_covariance: (K + 1, d, d) `P⁺_j` after knot j's update (before its clone).
        predicted_covariance: (K, d, d) `P⁻_{j+1}` before knot j + 1's update.
        transition: (K, d, d) `A_j`, from the error after knot j's update to the predicted
            error at knot j + 1.
        correction: (K, d) `d_{j+1}`, the filter's correction at knot j + 1, `x̂⁺ ⊖ x̂⁻`.
        reset: (K, d, d) the reset Jacobians `R_{j+1}` of those corrections (None: identity,
            a linear model).

    Returns:
        (K + 1, d) the smoothed errors `m_j` relative to the filtered states and (K + 1, d, d)
        their covariances `Pˢ_j`.
    """
    p_last = filtered_covariance[-1]
    if reset is None:
        reset = jnp.broadcast_to(jnp.eye(p_last.shape[0], dtype=p_last.dtype), transition.shape)

    def back(carry, inputs):
        m_next, ps_next = carry
        p_f, p_p, a, d, r = inputs
        back_m = jnp.linalg.solve(r, m_next)
        back_p = jnp.linalg.solve(r, jnp.linalg.solve(r, ps_next).T)  # R⁻¹ Pˢ R⁻ᵀ
        diag = jnp.diagonal(p_p)
        known = diag <= 0.0  # exactly known states (module note)
        p_solve = p_p + jnp.diag(jnp.where(known, 1.0, 0.0).astype(p_p.dtype))
        chol = jnp.linalg.cholesky(p_solve)
        cross = a @ p_f  # (P⁺ Aᵀ)ᵀ
        gain = jax.scipy.linalg.cho_solve((chol, True), cross).T
        gain = jnp.where(known[None, :], 0.0, gain)
        m = gain @ (d + back_m)
        ps = symmetrize(p_f + gain @ (back_p - p_p) @ gain.T)
        return (m, ps), (m, ps)

    zero = jnp.zeros(p_last.shape[:1], p_last.dtype)
    _, (ms, pss) = lax.scan(
        back, (zero, p_last),
        (filtered_covariance[:-1], predicted_covariance, transition, correction, reset),
        reverse=True,
    )  # fmt: skip
    return jnp.concatenate([ms, zero[None]]), jnp.concatenate([pss, p_last[None]])


def _minus(a: FilterState, b: FilterState) -> Array:
    """`a ⊖ b` on the augmented state (24): `state.boxminus` and the clone's."""
    dq = quaternion.log(quaternion.multiply(quaternion.conjugate(b.clone_quaternion),
                                            a.clone_quaternion))  # fmt: skip
    return jnp.concatenate(
        [boxminus(a.nominal, b.nominal), a.clone_position - b.clone_position, dq], axis=-1
    )


def smooth(
    outputs: RunOutputs,
    knots: Int[Array, " k"],
    initial: FilterState,
    clone_after: Bool[Array, " n"],
) -> Smoothed:
    """The smoothed states at the initial state and at the steps `knots` of a filter run.

    Args:
        outputs: of `eskf.run(..., smoother=True)`.
        knots: (K,) the increasing indices of the steps with a measurement or a clone, all
            of them and only those (the run restarts its transition there; e.g. the frame
            steps of a relative-pose run).
        initial: the run's initial `FilterState`.
        clone_after: (n,) the run's `inputs.clone_after`.

    Returns:
        `Smoothed` at K + 1 knots. Pure, jit-able, differentiable.
    """
    if outputs.smoother is None:
        raise ValueError("smooth needs the outputs of eskf.run(..., smoother=True)")
    terms = outputs.smoother
    at = lambda tree: jax.tree.map(lambda x: x[knots], tree)  # noqa: E731
    predicted, updated = at(terms.predicted), at(terms.updated)
    dtype = initial.covariance.dtype
    eye = jnp.eye(DIM, dtype=dtype)
    cloned = jnp.concatenate([jnp.zeros((1,), bool), jnp.asarray(clone_after)[knots[:-1]]])
    before = jnp.where(cloned[:, None, None], clone_map(dtype)[None], eye[None])
    transition = terms.transition[knots] @ before
    p_filtered = jnp.concatenate([initial.covariance[None], updated.covariance])
    correction = _minus(updated, predicted)
    m, ps = rts(p_filtered, predicted.covariance, transition, correction,
                jax.vmap(reset_jacobian)(correction))
    filtered = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), initial.nominal,
                            updated.nominal)  # fmt: skip
    states = boxplus(filtered, m[:, :ERROR_DIM])
    pose = jnp.concatenate([jnp.arange(0, 3), jnp.arange(6, 9)])
    return Smoothed(states, ps, ps[:, pose][:, :, pose], filtered)
