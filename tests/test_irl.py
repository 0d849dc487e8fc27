"""Offline IRL (eq. 2): the maximum-likelihood weights under the Boltzmann model."""

import numpy as np
import pytest
from corrigible.errors import ParameterError
from corrigible.irl import maxent_irl


def boltzmann_demos(pool, theta, n, rng):
    logits = -pool @ theta
    p = np.exp(logits - logits.max())
    p /= p.sum()
    return pool[rng.choice(len(pool), size=n, p=p)]


def test_recovers_the_weights_that_generated_the_demonstrations():
    # Demonstrations drawn from the Boltzmann model over a finite set of
    # trajectories, with that set as the sample for Z: the estimator is then
    # consistent, so many demonstrations give back theta*.
    rng = np.random.default_rng(0)
    pool = rng.uniform(0.0, 4.0, size=(400, 3))
    theta_star = np.array([1.5, 0.3, 0.8])
    demos = boltzmann_demos(pool, theta_star, 20000, rng)
    r = maxent_irl(demos, pool, l2=1e-9, include_demos=False).check()
    assert np.all(np.argsort(r.theta) == np.argsort(theta_star))
    assert np.allclose(r.theta, theta_star, rtol=0.1), r.theta


def test_the_answer_is_a_stationary_point_of_the_likelihood():
    rng = np.random.default_rng(1)
    demos = rng.uniform(0, 1, size=(5, 4))
    samples = rng.uniform(0, 3, size=(60, 4))
    l2 = 1e-2
    r = maxent_irl(demos, samples, l2=l2).check()
    pool = np.vstack([demos, samples])

    def loglik(theta):
        logits = -pool @ theta
        m = logits.max()
        return (
            -theta @ demos.sum(0)
            - len(demos) * (m + np.log(np.exp(logits - m).sum()))
            - l2 * theta @ theta
        )

    h = 1e-6
    grad = np.array(
        [(loglik(r.theta + h * e) - loglik(r.theta - h * e)) / (2 * h) for e in np.eye(4)]
    )
    assert np.abs(grad).max() < 1e-5
    assert loglik(r.theta) >= max(loglik(r.theta + 0.01 * rng.normal(size=4)) for _ in range(20))
    assert abs(r.log_likelihood - loglik(r.theta)) < 1e-9


def test_bad_input():
    with pytest.raises(ParameterError):
        maxent_irl(np.ones((2, 3)), np.ones((4, 2)))
    with pytest.raises(ParameterError):
        maxent_irl(np.full((2, 3), np.nan), np.ones((4, 3)))
    with pytest.raises(ParameterError):
        maxent_irl(np.ones((2, 3)), np.ones((4, 3)), l2=0.0)


def test_a_scenario_can_start_from_irl_weights():
    # `[learner] initial = "irl"`: theta-hat from the simulated human's
    # demonstrations in the training layout ranks the features as the human does.
    from corrigible.runner import run_scenario
    from corrigible.scenario import bundled, parse

    text = bundled()["vase"].replace("[learner]\n", '[learner]\ninitial = "irl"\n', 1)
    scenario = parse(text, "vase-irl")
    assert scenario.learner_initial == "irl"
    r = run_scenario(scenario, simulate=False)
    theta = r.theta_before
    assert theta["vase"] > theta["laptop"] > 0  # the human's weights are vase 4, laptop 1
