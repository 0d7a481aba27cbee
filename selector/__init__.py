"""edgecloud's selection policy library: when should a robot also call the slow, accurate model?

Pure Python and NumPy (no model, network or service code), after Ghosh, Chinchali and Duggirala,
*Interpretable Trade-offs Between Robot Task Accuracy and Compute Efficiency*:

* :mod:`selector.reward`: cost and reward of Eq. 1;
* :mod:`selector.decision`: Theorem 1 / Lemma 1 and the :class:`Decision` record;
* :mod:`selector.estimators`: loss-gap estimators (Eq. offPolLR, Eq. offPolDNN, an empirical table);
* :mod:`selector.calibration`: fitting epsilon, delta, M and the table from paired samples;
* :mod:`selector.policies`: Fast, Slow, Random, Oracle and Selector, by name;
* :mod:`selector.cost`: the measured ``c_slow``; :mod:`selector.budget`: budget mode;
* :mod:`selector.online`: the gap table learned from traffic, and a drift alarm;
* :mod:`selector.benchmark`: scoring policies on a stream.

Example::

    >>> from selector import RewardWeights, LinearRegressionBound, make_policy
    >>> policy = make_policy("selector", estimator=LinearRegressionBound(epsilon=0.1))
    >>> d = policy.decide([0.9, 0.8, 0.7, 0.9], c_slow=2.5, weights=RewardWeights(alpha=1, beta=0.003))
    >>> d.model, d.reason
    ('slow', 'estimated loss gap 0.02273 (from sq_norm = 2.75) > threshold 0.0075 = lambda 0.003 x c_slow 2.5')
"""

from __future__ import annotations

from selector.benchmark import Headline, PolicyRun, Summary, headline, score_actions, stream_losses, summarize
from selector.budget import Budget, BudgetedPolicy
from selector.calibration import (
    Calibration,
    calibrate,
    fit_epsilon,
    per_sample_epsilon,
    physical_loss_bound,
)
from selector.cost import CostSnapshot, CostTracker
from selector.decision import Decision, decide, threshold
from selector.errors import CalibrationError, ConfigError, SchemaError, SelectorError, UnknownNameError
from selector.estimators import DNNBound, EmpiricalGap, GapTable, LinearRegressionBound, LossGapEstimator, fit_gap_table
from selector.online import CusumDetector, OnlineGap, OnlineGapTable
from selector.policies import (
    SERVING_ESTIMATORS,
    SERVING_POLICIES,
    FastPolicy,
    OraclePolicy,
    Policy,
    RandomPolicy,
    SelectorPolicy,
    ServingEstimator,
    ServingPolicy,
    SlowPolicy,
    available_policies,
    make_policy,
    register_policy,
)
from selector.reward import Costs, RewardWeights, cost, reward, squared_l2

__all__ = [
    "Budget",
    "BudgetedPolicy",
    "Calibration",
    "CalibrationError",
    "ConfigError",
    "CostSnapshot",
    "CostTracker",
    "CusumDetector",
    "Costs",
    "DNNBound",
    "Decision",
    "EmpiricalGap",
    "FastPolicy",
    "GapTable",
    "Headline",
    "LinearRegressionBound",
    "LossGapEstimator",
    "OnlineGap",
    "OnlineGapTable",
    "OraclePolicy",
    "Policy",
    "PolicyRun",
    "RandomPolicy",
    "RewardWeights",
    "SchemaError",
    "SelectorError",
    "SelectorPolicy",
    "SlowPolicy",
    "Summary",
    "UnknownNameError",
    "SERVING_ESTIMATORS",
    "SERVING_POLICIES",
    "ServingEstimator",
    "ServingPolicy",
    "available_policies",
    "calibrate",
    "cost",
    "decide",
    "fit_epsilon",
    "fit_gap_table",
    "headline",
    "make_policy",
    "per_sample_epsilon",
    "physical_loss_bound",
    "register_policy",
    "reward",
    "score_actions",
    "squared_l2",
    "stream_losses",
    "summarize",
    "threshold",
]
