"""A robot never receives a non-finite action: the chunk a policy returns is checked, and a refused one names the
input that drove it out of range.

    findings = far_outside("observation['state']", network_state, stats, "mean_std", dataset="main")
    check_chunk(actions, findings)        # NonFiniteActionError naming the largest finding, else a plain chunk

Inputs are compared with the export's dataset statistics in the network's units (what `normalize` gives): an
entry more than `FAR_OUTSIDE` from the training data's centre (10 standard deviations for "mean_std", 10
half-ranges for "min_max") is far outside what the model saw. `Policy.sample_batch` logs such an input once per
entry (the chunk may still be finite, and wrong), and `check_chunk` names the largest when the chunk is NaN or
inf. The policy server checks the chunk of any policy it serves the same way before replying.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pointvla_jax.data.normalization import unnormalize

FAR_OUTSIDE = 10.0  # |normalised value| past this is far outside the dataset statistics
_UNITS = {"mean_std": "standard deviations from the mean", "min_max": "half-ranges from the centre of the range"}


class NonFiniteActionError(ValueError):
    """The sampled action chunk holds NaN or inf values; it was not returned."""


def far_outside(name: str, network_values, stats: dict, method: str, dataset: str = "",
                limit: float = FAR_OUTSIDE, rows: Sequence[str] | None = None) -> list[tuple[float, str]]:
    """[(distance, description)] of the entries of `network_values` (..., D), normalised values, whose magnitude
    exceeds `limit` or is not finite, largest first, each described with its raw value and its statistic.

    Args:
      name: how the caller names the input (`observation['state']`, `realtime.previous_actions`).
      network_values: the input in network units, (D,) or (B, D) or (B, T, D).
      stats: its {"mean", "std", "min", "max"} (D,) statistics; method: their normalisation.
      dataset: the statistics' dataset, for the message.
      rows: per leading index, the name of the row (B > 1 observations), else the index is written in brackets.
    """
    network = np.asarray(network_values, np.float64)
    distance = np.where(np.isfinite(network), np.abs(network), np.inf)
    raw = np.asarray(unnormalize(network, {k: np.asarray(v, np.float64) for k, v in stats.items()}, method))
    found = []
    for index in zip(*np.nonzero(distance > limit)):
        *lead, dim = (int(i) for i in index)
        where = (rows[lead[0]] if rows is not None and lead else name) + \
            "".join(f"[{i}]" for i in (lead[1:] if rows is not None else lead)) + f"[{dim}]"
        statistic = (f"mean {float(stats['mean'][dim]):.4g}, std {float(stats['std'][dim]):.4g}" if method == "mean_std"
                     else f"min {float(stats['min'][dim]):.4g}, max {float(stats['max'][dim]):.4g}")
        of = f"dataset {dataset!r}" if dataset else "the dataset"
        found.append((float(distance[index]), f"{where} = {float(raw[index]):.4g} is {float(distance[index]):.3g} "
                                              f"{_UNITS.get(method, 'units')} of {of} ({statistic})"))
    return sorted(found, key=lambda item: -item[0])


def check_chunk(actions, findings: Sequence[tuple[float, str]] = (), source: str = "the policy") -> np.ndarray:
    """`actions` as a float32 array, or NonFiniteActionError when any value is NaN or inf, naming the largest of
    `findings` (`far_outside` of every input) as what drove it, or saying that no input was out of range."""
    actions = np.asarray(actions, np.float32)
    bad = ~np.isfinite(actions)
    if not bad.any():
        return actions
    if findings:
        more = f" (and {len(findings) - 1} more entries far outside)" if len(findings) > 1 else ""
        cause = f"the input that drove it out of range: {sorted(findings, key=lambda f: -f[0])[0][1]}{more}"
    else:
        cause = ("no input is far outside the dataset statistics: the export's params may hold NaN or inf "
                 "(re-export it), or its statistics may be wrong")
    raise NonFiniteActionError(f"{source}'s action chunk {actions.shape} has {int(bad.sum())} NaN or inf values of "
                               f"{actions.size} and was not returned; {cause}")
