"""Levenberg-Marquardt driven from Python, for graphs of many Python factors (the batch's).

gtsam's own LevenbergMarquardtOptimizer hands its internal Values to every gtsam.CustomFactor
callback, and pybind11 copies a Values it does not own on the way into Python: each factor's
evaluation then costs the size of the whole graph, a recording's solve the square of its length
(measured: 0.6 s to linearise 150 frames inside the optimiser, 20 s for 600; the same graph's
`linearize` called from Python on a Values Python owns, 0.1 s and 0.4 s). Here every evaluation is
on a Values Python owns, so each costs its factor alone; the algorithm is gtsam's (isotropic
damping λI, λ divided by the factor on success and multiplied on failure, its stopping rules), on
the same parameters (fidex_graph.solve.policy.lm_params). A tall linear factor (an image's corners:
~1000 rows over 14 columns, 128 kB) is kept as its Hessian (1.5 kB), which the Cholesky elimination
forms anyway: the solve's memory is then the graph's, not its corners' Jacobians.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fidex_graph.graph import keys


def optimise(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, params: gtsam.LevenbergMarquardtParams,
             ordering: gtsam.Ordering) -> tuple[gtsam.Values, int]:
    """(the solution, iterations) of `graph` from `values`; the result's error is never above the start's."""
    current, error = values, graph.error(values)
    damping = params.getlambdaInitial()
    dimensions = [(key, keys.dimension(key)) for key in values.keys()]
    iterations = 0
    while iterations < params.getMaxIterations():
        linear = linearise(graph, current)
        step = None
        while damping <= params.getlambdaUpperBound():
            trial = current.retract(_damped(linear, dimensions, damping).optimize(ordering))
            trial_error = graph.error(trial)
            if trial_error <= error:
                step = trial, trial_error
                damping = max(damping / params.getlambdaFactor(), params.getlambdaLowerBound())
                break
            damping *= params.getlambdaFactor()
        iterations += 1
        if step is None:  # no damping lowers the error: at the minimum as far as the linearisation can tell
            break
        (current, new_error), previous = step, error
        error = new_error
        if _converged(params, previous, new_error):
            break
    return current, iterations


def linearise(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
    """`graph` linearised at `values` (a Values Python owns), each factor with more rows than columns as
    its Hessian."""
    linear = gtsam.GaussianFactorGraph()
    for index in range(graph.size()):
        factor = graph.at(index)
        if factor is None:
            continue
        piece = factor.linearize(values)
        if isinstance(piece, gtsam.JacobianFactor) and piece.rows() > piece.cols():
            piece = gtsam.HessianFactor(piece)
        linear.push_back(piece)
    return linear


def _damped(linear: gtsam.GaussianFactorGraph, dimensions: list[tuple[int, int]], damping: float):
    """`linear` with λI added to its information: a unit prior of weight sqrt(λ) at zero on every variable."""
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    root, unit = np.sqrt(damping), {}
    for key, dimension in dimensions:
        if dimension not in unit:
            unit[dimension] = gtsam.noiseModel.Unit.Create(dimension)
        damped.push_back(gtsam.JacobianFactor(key, root * np.eye(dimension), np.zeros(dimension), unit[dimension]))
    return damped


def _converged(params: gtsam.LevenbergMarquardtParams, previous: float, error: float) -> bool:
    """gtsam's stopping rule: the error small enough, or its decrease, absolute or relative."""
    decrease = previous - error
    return error <= params.getErrorTol() or decrease <= params.getAbsoluteErrorTol() or \
        decrease <= params.getRelativeErrorTol() * previous
