"""Marginal covariances of a recording's graph in time linear in its length.

A recording's information matrix is block tridiagonal over its frames (a motion factor ties
each frame to the next) with an arrow to the variables every frame shares (the static camera,
the offsets, the play):

    H = [[A, E], [E^T, C]],   A block tridiagonal over the frames, C the shared block.

gtsam.Marginals walks the Bayes tree from each variable to the root, which for a chain of T
frames costs O(T) a variable, O(T^2) a recording. Here, with S = C - E^T A^-1 E (the shared
block's Schur complement),

    cov(frame t) = (A^-1)_tt + X_t S^-1 X_t^T,  X = A^-1 E,   cov(shared) = S^-1,

where the diagonal blocks of A^-1 come from one forward and one backward block recursion and X
from one block-tridiagonal solve: O(T) in all. The information is gtsam's linearisation of the
graph at the solution, so the numbers are the same as gtsam.Marginals' (tested to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.levenberg_marquardt import linearise


@dataclass(frozen=True)
class Layout:
    """Where each variable sits: frame t's block, or the shared block, and at which columns."""

    frames: list[list[int]]  # the keys of each frame's block, in order
    shared: list[int]  # the keys every frame may touch

    def locate(self) -> dict[int, tuple[int, int]]:
        """key -> (block, first column); block -1 is the shared one."""
        out = {}
        for block, block_keys in enumerate(self.frames):
            column = 0
            for key in block_keys:
                out[key] = (block, column)
                column += keys.dimension(key)
        column = 0
        for key in self.shared:
            out[key] = (-1, column)
            column += keys.dimension(key)
        return out

    def sizes(self) -> tuple[list[int], int]:
        return [sum(keys.dimension(k) for k in block) for block in self.frames], \
            sum(keys.dimension(k) for k in self.shared)


@dataclass
class Marginals:
    frame_covariances: list[np.ndarray]  # per frame block, its keys' joint covariance
    shared_covariance: np.ndarray
    layout: Layout
    _where: dict[int, tuple[int, int]] = field(init=False, repr=False)

    def __post_init__(self):
        self._where = self.layout.locate()

    def of(self, *of_keys: int) -> np.ndarray:
        """The joint marginal covariance of variables of one block (their tangent spaces, in order)."""
        located = [self._where[key] for key in of_keys]
        if len({block for block, _ in located}) != 1:
            raise ValueError("variables of different blocks")
        block = located[0][0]
        covariance = self.shared_covariance if block < 0 else self.frame_covariances[block]
        index = np.concatenate([np.arange(column, column + keys.dimension(key)) for key, (_, column) in
                                zip(of_keys, located)])
        return covariance[np.ix_(index, index)]


def marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, layout: Layout) -> Marginals:
    """Every frame block's and the shared block's marginal covariance at `values`.

    Every factor may touch the shared block and at most two consecutive frames; ValueError otherwise.
    """
    diagonal, upper, arrow, shared = _information(linearise(graph, values), layout)
    inverse_diagonal, solve = _block_tridiagonal(diagonal, upper)
    across = solve(arrow)  # X = A^-1 E, per frame (d_t, m)
    schur = shared - sum(e.T @ x for e, x in zip(arrow, across))
    shared_covariance = _inverse(schur)
    frame_covariances = [d + x @ shared_covariance @ x.T for d, x in zip(inverse_diagonal, across)]
    return Marginals(frame_covariances, shared_covariance, layout)


def _information(linear: gtsam.GaussianFactorGraph, layout: Layout):
    """The blocks of H = J^T J: frame diagonals (T), frame t with t+1 (T-1), frame t with the shared (T), shared."""
    where = {key: (block, np.arange(start, start + keys.dimension(key))) for key, (block, start) in
             layout.locate().items()}
    sizes, shared_size = layout.sizes()
    count = len(sizes)
    diagonal = [np.zeros((d, d)) for d in sizes]
    upper = [np.zeros((sizes[t], sizes[t + 1])) for t in range(count - 1)]
    arrow = [np.zeros((d, shared_size)) for d in sizes]
    shared = np.zeros((shared_size, shared_size))
    for index in range(linear.size()):
        factor = linear.at(index)
        if factor is None:
            continue
        information = _factor_information(factor)
        groups = _columns_by_block(factor.keys(), where)
        frames = [block for block in groups if block >= 0]
        if frames and max(frames) - min(frames) > 1:
            raise ValueError("a factor ties frames that are not neighbours")
        for a_block, (a_factor, a_columns) in groups.items():
            for b_block, (b_factor, b_columns) in groups.items():
                # the lower triangle's blocks are the transposes: skipped
                if b_block < 0:
                    target = shared if a_block < 0 else arrow[a_block]
                elif a_block == b_block:
                    target = diagonal[a_block]
                elif a_block >= 0 and b_block == a_block + 1:
                    target = upper[a_block]
                else:
                    continue
                target[np.ix_(a_columns, b_columns)] += information[np.ix_(a_factor, b_factor)]
    return diagonal, upper, arrow, shared


def _columns_by_block(factor_keys, where: dict[int, tuple[int, np.ndarray]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """block -> (the factor's columns in it, their columns in the block): a factor's information is
    then added a block pair at a time, not a key pair at a time."""
    groups: dict[int, tuple[list, list]] = {}
    column = 0
    for key in factor_keys:
        block, columns = where[key]
        factor_columns, block_columns = groups.setdefault(block, ([], []))
        factor_columns.append(np.arange(column, column + len(columns)))
        block_columns.append(columns)
        column += len(columns)
    return {block: (np.concatenate(f), np.concatenate(b)) for block, (f, b) in groups.items()}


def _factor_information(factor) -> np.ndarray:
    """J^T J of one linear factor, columns in its keys' order."""
    if isinstance(factor, gtsam.JacobianFactor):
        jacobian, _ = factor.jacobian()
        return jacobian.T @ jacobian
    return factor.information()


def _block_tridiagonal(diagonal: list[np.ndarray], upper: list[np.ndarray]):
    """The diagonal blocks of A^-1, and a solver of A X = B, for A block tridiagonal and positive definite.

    Forward elimination gives the Schur complements S_t = D_t - U_{t-1}^T S_{t-1}^-1 U_{t-1};
    the last inverse block is S_T^-1 and the backward recursion
    Sigma_t = S_t^-1 + G_t Sigma_{t+1} G_t^T with G_t = S_t^-1 U_t gives the others.
    """
    count = len(diagonal)
    schur, schur_inverse = [None] * count, [None] * count
    for t in range(count):
        s = diagonal[t] if t == 0 else diagonal[t] - upper[t - 1].T @ schur_inverse[t - 1] @ upper[t - 1]
        schur[t], schur_inverse[t] = s, _inverse(s)
    gains = [schur_inverse[t] @ upper[t] for t in range(count - 1)]
    inverse_diagonal = [None] * count
    inverse_diagonal[-1] = schur_inverse[-1]
    for t in range(count - 2, -1, -1):
        inverse_diagonal[t] = schur_inverse[t] + gains[t] @ inverse_diagonal[t + 1] @ gains[t].T

    def solve(rhs: list[np.ndarray]) -> list[np.ndarray]:
        # Forward: y_t = b_t - U_{t-1}^T S_{t-1}^-1 y_{t-1}; backward: x_t = S_t^-1 (y_t - U_t x_{t+1}).
        y = [None] * count
        for t in range(count):
            y[t] = rhs[t] if t == 0 else rhs[t] - upper[t - 1].T @ (schur_inverse[t - 1] @ y[t - 1])
        x = [None] * count
        x[-1] = schur_inverse[-1] @ y[-1]
        for t in range(count - 2, -1, -1):
            x[t] = schur_inverse[t] @ (y[t] - upper[t] @ x[t + 1])
        return x

    return inverse_diagonal, solve


def _inverse(matrix: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive (semi)definite block, the pseudo-inverse where singular."""
    matrix = 0.5 * (matrix + matrix.T)
    try:
        factor = np.linalg.cholesky(matrix)
        identity = np.eye(len(matrix))
        inverse_factor = np.linalg.solve(factor, identity)
        return inverse_factor.T @ inverse_factor
    except np.linalg.LinAlgError:
        return np.linalg.pinv(matrix, hermitian=True)
