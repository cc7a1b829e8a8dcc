"""
Seed Figure 2 in numbers: far from the data the stationary classes return to the prior.

Every class is fitted by BC (tiny and short, the same for all) to the bimodal 1-D toy data of
csil_ros/bench/figure2.py, states in [-1, 1]. Far from the data the stationary classes (HetStat,
stationary flow) stay near the prior: small KL to the uniform prior (the coherent reward near
0, seed Definition 1), the prior's spread, a mean near 0. The MLP and the MLP-fed flow do not:
their means extrapolate to the action limits. The states probed are the report's far band,
|s| in [10, 50]: nearer, a few data widths out, the stationary flow-matching velocity has not
vanished yet after the figure's longer training (see the report's near band).
"""

from csil_ros.bench.figure2 import (band_states, BANDS, CLASSES, far_statistics, figure,
                                    STATIONARY, symlog_states, toy_demonstrations, train)
import pytest
import torch

FAR = band_states(*BANDS['far'])


@pytest.fixture(scope='module')
def demos():
    return toy_demonstrations()


@pytest.fixture(scope='module')
def fitted(demos):
    torch.set_num_threads(1)
    return {kind: train(kind, demos, steps=400, width=64, features=64, batch_size=128)
            for kind in CLASSES}


def _demo_log_likelihood(policy, demos):
    with torch.no_grad():
        return float(policy(torch.as_tensor(demos.observation)).log_prob(
            torch.as_tensor(demos.action)).mean())


def test_every_class_fits_the_data_and_the_flow_fits_both_branches(fitted, demos):
    fit = {kind: [_demo_log_likelihood(p, demos) for p in pair] for kind, pair in fitted.items()}
    for kind, (initial, trained) in fit.items():
        assert trained > initial + 0.2, f'{kind} did not fit: {initial:.2f} -> {trained:.2f}'
    # Two branches: one tanh-Gaussian covers them with one wide mode, the flow splits it.
    assert fit['flow'][1] > fit['hetstat'][1] + 0.5, fit


@pytest.mark.parametrize('kind', STATIONARY)
def test_stationary_classes_return_to_the_prior_far_from_the_data(fitted, kind):
    initial, trained = fitted[kind]
    prior, far = far_statistics(initial, FAR), far_statistics(trained, FAR)
    assert prior['kl_to_prior'] < 0.15 and prior['abs_mean'] < 0.05, prior
    assert far['kl_to_prior'] < 1.0, far
    assert far['abs_mean'] < 0.4 and abs(far['std'] - prior['std']) < 0.1, (prior, far)


@pytest.mark.parametrize('kind', sorted(set(CLASSES) - set(STATIONARY)))
def test_heteroscedastic_classes_extrapolate_away_from_the_prior(fitted, kind):
    far = far_statistics(fitted[kind][1], FAR)
    assert far['kl_to_prior'] > 2.0 and far['abs_mean'] > 0.6, far


def test_figure_is_a_small_png(fitted, demos, tmp_path):
    path = tmp_path / 'figure2.png'
    figure(fitted, demos, symlog_states(50.0, 61), str(path), per_state=8)
    data = path.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) < 200_000
