"""Identifiability at the optimum: Fisher information ``J^T J``, rank, conditioning, errors.

The residuals are differentiated (``jax.jacfwd``) in the natural parameters
``(K, c[, time_constant_s, delay_events])``, with ``c`` moved only within ``sum c = 1``
(an orthonormal basis of the sum-zero directions). After scaling each column to unit norm,
the singular values of ``J`` give

- the **rank**: directions with ``s_i / s_max <= rank_rtol`` are *not determined* by the
  data -- moving the parameters along them leaves the fit unchanged;
- the **condition number** ``s_max / s_min``: above ``condition_warn`` the weakest
  directions are *poorly determined*;
- **standard errors** from ``sigma^2 (J^T J)^+`` with ``sigma^2 = SSE / (N - rank)``; a
  parameter that moves along an undetermined direction gets none (``None``).

Each undetermined or poorly determined direction is named in words as a parameter
combination (e.g. ``c_1 - c_2 + c_3 - c_4``), with the known structural reasons:

- ``tustin``: ``S(-1) = 0``, the alternating pattern in firing order never reaches the
  sensor; in steady state ``c_1 - c_2 + c_3 - c_4`` is then not determined.
- steady-state sets only determine the mean level and ``H(z) = M(z) D(z) S(z)`` at
  ``z = i`` and ``z = -1`` (three real numbers), so the three free taps and the sensor's
  time constant and delay cannot all be fitted from them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .._export import SMALL_PROGRAM_OPTIONS, exported_jit
from ..plant.event_model import EventModelParams
from .objective import ObjectiveSpec, get_objective, residuals
from .space import SpaceLayout


@dataclass
class Identifiability:
    """What the data determine at the optimum (plain Python / numpy).

    **Fields:** ``names``: natural parameter names; ``std_errors``: name -> standard error
    or ``None`` (not determined); ``rank`` of the ``n_free`` free directions (``c`` has
    ``n_taps - 1``); ``condition_number`` (column-scaled); ``singular_values`` (scaled,
    relative to the largest); ``sigma``: residual standard deviation [A/F];
    ``undetermined`` / ``poorly_determined``: the combinations in words; ``warnings``;
    ``dispersion``: the fitted group means' scatter over what ``sigma`` predicts for them
    (:func:`group_dispersion`; 1 where the residuals are not group means). The standard
    errors count the samples as independent; where the dispersion is above 1 they are too
    small by about ``sqrt(dispersion)`` (they are not scaled: the known-input observer's
    prior reads them, and on OpenWAM the scaled prior estimated worse, README).
    """

    names: tuple[str, ...]
    std_errors: dict[str, float | None]
    rank: int
    n_free: int
    condition_number: float
    singular_values: list[float]
    sigma: float
    undetermined: list[str] = field(default_factory=list)
    poorly_determined: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    dispersion: float = 1.0

    def to_dict(self) -> dict:
        return {"rank": self.rank, "n_free": self.n_free,
                "condition_number": _json_float(self.condition_number),
                "singular_values": [_json_float(s) for s in self.singular_values],
                "sigma_afr": _json_float(self.sigma), "dispersion": _json_float(self.dispersion),
                "undetermined": list(self.undetermined),
                "poorly_determined": list(self.poorly_determined)}


def _json_float(x):
    x = float(x)
    return x if math.isfinite(x) else None


def sum_zero_basis(m: int) -> np.ndarray:
    """Orthonormal basis of ``{x in R^m : sum x = 0}``, shape (m, m - 1)."""
    q, _ = np.linalg.qr(np.eye(m) - 1.0 / m)
    return q[:, : m - 1] * np.sign(np.diag(q)[: m - 1])


def _reduced_to_params(theta, base: EventModelParams, B, layout: SpaceLayout) -> EventModelParams:
    n, m = layout.n_cyl, layout.n_taps
    K = base.K + theta[:n]
    c = base.c + B @ theta[n:n + m - 1]
    T, d = base.time_constant_s, base.delay_events
    if layout.fit_sensor:
        T, d = T + theta[n + m - 1], d + theta[n + m]
    return base._replace(K=K, c=c, time_constant_s=T, delay_events=d)


@exported_jit(static_argnames=("layout", "spec"), compiler_options=SMALL_PROGRAM_OPTIONS)
def jacobian_batch(base: EventModelParams, data, *, layout: SpaceLayout, spec: ObjectiveSpec):
    """Residuals and their Jacobian in the reduced natural parameters, vmapped over a batch.

    **Returns:** ``(r, J)``, shapes (B, M) and (B, M, n_free).
    """
    B = jnp.asarray(sum_zero_basis(layout.n_taps), base.c.dtype)
    n_free = layout.dim

    def one(p, d):
        f = lambda th: residuals(_reduced_to_params(th, p, B, layout), d, spec)
        th0 = jnp.zeros(n_free, p.c.dtype)
        J, r = jax.jacfwd(lambda th: (lambda r: (r, r))(f(th)), has_aux=True)(th0)  # one trace
        return r, J

    return jax.vmap(one)(base, data)


def describe_combination(names, vec, *, tol: float = 0.05) -> str:
    """A direction in parameter space as a combination in words, e.g. ``c_1 - c_2 + c_3``.

    The vector is scaled so that its largest entry is 1 and its first significant entry is
    positive; entries below ``tol`` (relative) are left out.
    """
    v = np.asarray(vec, dtype=float)
    v = v / np.max(np.abs(v))
    sig = np.nonzero(np.abs(v) >= tol)[0]
    if v[sig[0]] < 0:
        v = -v
    terms = []
    for i in sig:
        a = v[i]
        mag = "" if abs(abs(a) - 1.0) < 0.02 else f"{abs(a):.2f} "
        sign = "-" if a < 0 else "+"
        terms.append((sign, f"{mag}{names[i]}"))
    text = terms[0][1] if terms[0][0] == "+" else f"-{terms[0][1]}"
    for sign, t in terms[1:]:
        text += f" {sign} {t}"
    return text


def _alternating(m: int) -> np.ndarray:
    return np.array([(-1.0) ** j for j in range(m)])


def group_dispersion(r, sigma: float, rank: int, n_groups: int | None) -> float:
    """How much more the fitted group means scatter than independent samples would let them.

    ``r``: the residuals of ``n_groups`` group means, each ``sqrt(n_g) (mean_g - yhat_g)``
    (zero for an unused group). Were the samples independent with standard deviation
    ``sigma``, each ``r_g`` would have variance ``sigma^2``; the ratio
    ``sum r^2 / ((n_groups - rank) sigma^2)`` (Pearson's dispersion of the means, the Birge
    ratio squared) says by how much the means vary more: samples correlated within a group
    (the sensor's lag passes the cycle-to-cycle charge scatter on to several samples in a row)
    and lack of fit both raise it. ``None`` groups, no degrees of freedom left or
    ``sigma = 0``: 1.
    """
    if n_groups is None or n_groups <= rank or not sigma > 0:
        return 1.0
    r = np.asarray(r, dtype=float)
    return float(np.sum(r * r) / ((n_groups - rank) * sigma ** 2))


def fisher_analysis(r, J, names, to_natural, sse: float, n_samples: float, *,
                    rank_rtol: float = 1e-7, condition_warn: float = 1e6,
                    explain=None, n_groups: int | None = None) -> Identifiability:
    """Rank, conditioning, standard errors and warnings from a residual Jacobian.

    **Arguments:** ``r``: shape (M,); ``J``: shape (M, n_free), in free coordinates;
    ``names``: the natural parameters; ``to_natural``: shape (len(names), n_free), maps a
    free-coordinate displacement to the natural parameters; ``sse``: the full sum of
    squares; ``n_samples``; ``explain(v) -> str``: an optional cause for a direction ``v``
    (natural coordinates), appended to its warning.
    """
    J = np.asarray(J, dtype=float)
    Tm = np.asarray(to_natural, dtype=float)
    col = np.linalg.norm(J, axis=0)
    col_safe = np.where(col > 0, col, 1.0)
    _, S, Vt = np.linalg.svd(J / col_safe, full_matrices=False)
    S = np.where(np.isfinite(S), S, 0.0)
    s_max = S[0] if S.size and S[0] > 0 else 1.0
    rel = S / s_max
    keep = rel > rank_rtol
    rank = int(keep.sum())
    cond = float(S[0] / S[-1]) if S[-1] > 0 else math.inf
    sigma = math.sqrt(max(sse, 0.0) / max(n_samples - rank, 1.0))
    dispersion = group_dispersion(r, sigma, rank, n_groups)
    V = Vt.T / col_safe[:, None]  # scaled -> free natural coordinates
    cov = Tm @ ((V[:, keep] / S[keep] ** 2) @ V[:, keep].T * sigma ** 2) @ Tm.T
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    null_dirs = [Tm @ V[:, i] for i in np.nonzero(~keep)[0]]
    involved = np.zeros(len(names), bool)
    for v in null_dirs:
        involved |= np.abs(v) > 1e-3 * np.max(np.abs(v))
    std_errors = {nm: (None if involved[i] else float(se[i])) for i, nm in enumerate(names)}
    weak = [i for i in np.nonzero(keep)[0] if S[0] / S[i] > condition_warn]
    undetermined = [describe_combination(names, v) for v in null_dirs]
    poorly = [describe_combination(names, Tm @ V[:, i]) for i in weak]
    cause = (lambda v, steady: "") if explain is None else explain
    warns: list[str] = []
    for text, v in zip(undetermined, null_dirs):
        warns.append(f"not identifiable: the data do not determine {text} (moving the parameters "
                     f"along this direction leaves the fit unchanged); the identified values "
                     f"along it are arbitrary{cause(v, True)}")
    for text, i in zip(poorly, weak):
        v = Tm @ V[:, i]
        warns.append(f"badly conditioned (condition number {S[0] / S[i]:.3g}): {text} is poorly "
                     f"determined by the data (one standard error moves the parameters by up "
                     f"to {sigma / S[i] * np.max(np.abs(v)):.3g} along it){cause(v, False)}")
    return Identifiability(tuple(names), std_errors, rank, J.shape[1], cond,
                           [float(x) for x in rel], sigma, undetermined, poorly, warns, dispersion)


def analyse(r, J, data, *, layout: SpaceLayout, spec: ObjectiveSpec, rank_rtol: float = 1e-7,
            condition_warn: float = 1e6, delay_events: float | None = None) -> Identifiability:
    """:func:`fisher_analysis` of the event model's residuals ``r`` (M,) and Jacobian ``J``
    (M, n_free) from :func:`jacobian_batch` (one batch entry), with the structural causes
    (``delay_events``: the delay at the optimum, for the fractional-delay zero at z = -1)."""
    r = np.asarray(r, dtype=float)
    n, m = layout.n_cyl, layout.n_taps
    names = layout.natural_names
    Tm = np.zeros((len(names), layout.dim))
    Tm[:n, :n] = np.eye(n)
    Tm[n:n + m, n:n + m - 1] = sum_zero_basis(m)
    if layout.fit_sensor:
        Tm[n + m:, n + m - 1:] = np.eye(2)
    obj = get_objective(spec.kind)
    sse = float(np.sum(r * r) + np.asarray(obj.offset(data)))
    n_samples = float(np.asarray(obj.n_samples(data)))
    alt = _alternating(m)

    def explain(v, undetermined: bool) -> str:
        vc = v[n:n + m]
        alternating = (np.linalg.norm(vc) > 0.5 * np.linalg.norm(v)
                       and abs(vc @ alt) / (np.linalg.norm(vc) * np.linalg.norm(alt)) > 0.95)
        half = delay_events is not None and abs(delay_events % 1.0 - 0.5) < 0.02
        if not alternating or (spec.discretisation != "tustin" and not half):
            return ""
        why = ("with the tustin discretisation S(-1) = 0" if spec.discretisation == "tustin" else
               f"with a delay of {delay_events:.3g} events (fractional part 0.5) D(-1) = 0")
        if undetermined:
            return (f"; cause: {why}, so the alternating pattern in firing order never reaches "
                    f"the sensor in steady state")
        return f"; cause: {why}, only the transients carry the alternating pattern in firing order"

    # the steady objective fits group means (one per set and phase, :func:`_steady_residuals`):
    # how much more they scatter than independent samples would (group_dispersion)
    n_groups = int(np.sum(np.asarray(data.count) > 0)) if spec.kind == "steady" else None
    out = fisher_analysis(r, J, names, Tm, sse, n_samples, rank_rtol=rank_rtol,
                          condition_warn=condition_warn, explain=explain, n_groups=n_groups)
    if spec.kind == "steady" and layout.fit_sensor:
        out.warnings.insert(0, "steady-state sets determine only the mean level and "
                               "H(z) = M(z) D(z) S(z) at z = i and z = -1 (three real numbers), "
                               "so the taps c, time_constant_s and delay_events cannot all be "
                               "fitted from them; use identify.objective=simulate (the "
                               "transitions between sets) or a sensor-step log for the sensor")
    return out


def seed_disagreement(names, seed_fitness, seed_params, std_errors: dict, sigma: float,
                      n_samples: float, n_free: int) -> str | None:
    """A warning when seeds end at different optima that the data cannot tell apart.

    ``J^T J`` is local: it cannot see a second optimum. Seeds whose sum of squares lies
    within ``n_free * sigma^2`` of the best one's fit equally well (a chi-square margin);
    if their parameters differ by more than 5 standard errors, the data do not decide
    between them.

    **Arguments:** ``seed_fitness``: shape (n_seeds,), eq. 17 per seed; ``seed_params``:
    shape (n_seeds, len(names)); ``std_errors``: name -> standard error or ``None``.
    """
    f = np.asarray(seed_fitness, dtype=float)
    x = np.asarray(seed_params, dtype=float)
    if f.size < 2 or not np.isfinite(f).any():
        return None
    sse = n_samples * (f / 100.0) ** 2
    best = int(np.nanargmin(sse))
    same = np.isfinite(sse) & (sse - sse[best] <= n_free * sigma ** 2)
    if same.sum() < 2:
        return None
    lo, hi = x[same].min(axis=0), x[same].max(axis=0)
    differ = []
    for j, nm in enumerate(names):
        se = std_errors.get(nm)
        tol = max(5.0 * (se if se is not None else 0.0), 1e-6)
        if hi[j] - lo[j] > tol:
            differ.append(f"{nm} {lo[j]:.4g} .. {hi[j]:.4g}")
    if not differ:
        return None
    return (f"{int(same.sum())} of {f.size} seeds end at different optima that fit equally well "
            f"(fitness {f[same].min():.6g} .. {f[same].max():.6g}, within the noise): the data do "
            f"not decide between them; parameters that differ: {'; '.join(differ)}")


def equivalent_taps_and_delay(c, delay_events, *, tol: float = 1e-9) -> list[tuple[np.ndarray, float]]:
    """Other ``(c, delay_events)`` with exactly the same mixing-and-delay response.

    With the delay fitted, the model sees only the product ``M(z) D(z)``: in ``x = z^-1``,
    ``x^i c(x) ((1 - f) + f x)`` for ``delay_events = i + f``. Every real negative root
    ``r`` of ``c(x) ((1 - f) + f x)`` can be taken as the delay's root instead:
    ``f' = 1 / (1 - r)``, ``c'(x) = c(x) ((1-f) + f x) / ((1-f') + f' x)``. Where ``c' >= 0``
    that is another exact minimum: the data cannot choose between them (a discrete
    ambiguity, invisible to ``J^T J`` at either point).

    **Returns:** the alternatives, each ``(c', i + f')`` (an empty list if there are none).
    """
    c = np.asarray(c, float)
    d = float(delay_events)
    i, f = math.floor(d), d - math.floor(d)
    Q = np.convolve(c, [1.0 - f, f])  # ascending powers of x
    out: list[tuple[np.ndarray, float]] = []
    for r in np.roots(Q[::-1]):
        if abs(r.imag) > 1e-9 * max(1.0, abs(r)) or r.real >= 0:
            continue
        fp = 1.0 / (1.0 - r.real)
        cp, rem = np.polydiv(Q[::-1], [fp, 1.0 - fp])
        cp = cp[::-1]
        if len(cp) != len(c) or np.max(np.abs(rem), initial=0.0) > tol or np.min(cp) < -tol:
            continue
        if abs(fp - f) < 1e-6:
            continue  # the delay's own root: the point itself
        cp = np.clip(cp, 0.0, None)
        if not any(abs(dd - (i + fp)) < 1e-6 for _, dd in out):
            out.append((cp / cp.sum(), i + fp))
    return out


def ambiguity_warning(c, delay_events) -> str | None:
    """A warning naming the alternatives of :func:`equivalent_taps_and_delay`, or ``None``."""
    alts = equivalent_taps_and_delay(c, delay_events)
    if not alts:
        return None
    listed = "; ".join(f"c = [{', '.join(f'{x:.4f}' for x in cp)}], delay_events = {dd:.4f}"
                       for cp, dd in alts)
    return (f"c and delay_events are not unique: the mixing taps and the fractional delay can "
            f"exchange a root of M(z) D(z), and {listed} fit exactly as well as the result "
            f"(the data cannot choose; prefer the one that matches the exhaust geometry, or fix "
            f"the delay from a sensor-step log)")


#: a parameter closer than this fraction of its search range to a bound counts as on it
ON_BOUND_FRACTION = 0.005


def bound_warnings(values: dict, bounds: dict) -> list[str]:
    """One warning per parameter that ended on its search bound (the optimum may lie beyond
    it). **Arguments:** ``values``: name -> number or list; ``bounds``: name -> ``(low,
    high)`` (a lower bound of 0 on the delay is physical and not warned about)."""
    out = []
    for name, (lo, hi) in bounds.items():
        if name not in values:
            continue
        tol = ON_BOUND_FRACTION * (hi - lo)
        for i, v in enumerate(np.atleast_1d(np.asarray(values[name], dtype=float))):
            label = name if np.ndim(values[name]) == 0 else f"{name}[{i + 1}]"
            if v >= hi - tol:
                side = f"upper bound {hi:.4g}"
            elif v <= lo + tol and not (name == "delay_events" and lo == 0.0):
                side = f"lower bound {lo:.4g}"
            else:
                continue
            out.append(f"{label} = {v:.4g} ended on its search {side}: the best fit may lie beyond it "
                       f"(widen the bound, identify.*_bounds*, or check the log)")
    return out


#: a tap below this share of the total, with a later tap above TAP_GAP_AFTER, is a gap
TAP_GAP_BELOW = 0.02
TAP_GAP_AFTER = 0.05


def implausible_taps(c) -> bool:
    """Whether mixing taps ``c`` (shape (n_taps,)) are implausible for a junction: the
    largest is third or later (see :func:`taps_warning`), or a tap is about zero
    (< ``TAP_GAP_BELOW``) with a later one that is not (> ``TAP_GAP_AFTER``): a mixture
    does not vanish for an event and come back."""
    c = np.asarray(c, dtype=float)
    if int(np.argmax(c)) >= 2:
        return True
    return any(c[j] < TAP_GAP_BELOW and c[j + 1:].max() > TAP_GAP_AFTER for j in range(len(c) - 1))


#: a tap below this is on its lower bound (zero): the fit's non-negativity constraint is active
TAP_ON_BOUND = 1e-3


def taps_on_bound(c) -> bool:
    """Whether a mixing tap of ``c`` (shape (n_taps,)) sits on its lower bound, zero (below
    :data:`TAP_ON_BOUND`): the unconstrained fit wanted a negative tap, which no junction
    has, so the sensor the taps were fitted with is suspect (a junction's response decays,
    it does not stop dead)."""
    return bool(np.min(np.asarray(c, dtype=float)) < TAP_ON_BOUND)


#: a tap after the peak that exceeds an earlier one after the peak by more than this is a dip
TAP_DIP_MARGIN = 0.05


def taps_dip(c) -> bool:
    """Whether the taps ``c`` (shape (n_taps,)) dip after their peak: a later tap above an
    earlier one (both after the peak) by more than :data:`TAP_DIP_MARGIN`, e.g. ``[0.62, 0.07,
    0.20, 0.11]``. A stirred junction's response decays once it has peaked; a dip is a sensor
    error traded into the taps, as a gap is (:func:`implausible_taps`), only not down to zero."""
    c = np.asarray(c, dtype=float)
    after = c[int(np.argmax(c)) + 1:]
    return any(after[j + 1:].max() > after[j] + TAP_DIP_MARGIN for j in range(len(after) - 1))


def suspect_taps(c) -> bool:
    """:func:`implausible_taps`, :func:`taps_on_bound` or :func:`taps_dip`: taps whose sensor
    the grid checks against its neighbours' (:func:`afrjax.workflows.grid.check_point_sensors`)."""
    return implausible_taps(c) or taps_on_bound(c) or taps_dip(c)


def taps_warning(c, delay_s: float | None, n_cyl: int = 4) -> str | None:
    """A warning when the mixing taps are implausible for a junction: the largest tap is
    not among the first two, i.e. the mixture would peak two or more events after the
    exhaust. The likely cause is a wrong sensor delay: in a periodic pattern a delay off by
    ``e`` events moves the taps' peak by ``e`` modulo ``n_cyl``, so a peak at ``c_(j+1)``
    means about ``j`` events too short or ``n_cyl - j`` too long."""
    c = np.asarray(c, dtype=float)
    j = int(np.argmax(c))
    if j < 2:
        return None
    assumed = "" if delay_s is None else f" (assumed {delay_s:.4g} s)"
    return (f"implausible taps c = [{', '.join(f'{v:.3f}' for v in c)}]: the largest is c_{j + 1}, so the "
            f"mixture would peak {j} events after the exhaust; the sensor delay{assumed} is likely off, "
            f"about {j} events too short or {n_cyl - j} too long: identify the sensor at this speed "
            f"(a sensor-step log, or identify.fit_sensor=true)")
