"""scipy's "precision loss" warning for a group whose values are all equal is silenced exactly there
(the test is computable and its result right); elsewhere warnings are left alone."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats as sps

from analysis.stats import one_way_anova, ttest

CONSTANT, VARIED = [3.2, 3.2, 3.2, 3.2], [3.0, 3.4, 3.6, 3.1]


def test_scipy_does_warn_on_a_constant_group():
    with pytest.warns(RuntimeWarning, match="Precision loss"):
        sps.ttest_ind(CONSTANT, VARIED)


@pytest.mark.parametrize("equal_var", [True, False])
def test_a_t_test_with_one_constant_group_is_computed_without_the_warning(equal_var):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = ttest(CONSTANT, VARIED, equal_var=equal_var)
    assert res["status"] == "ok" and res["sd1"] == 0.0
    # the same as with an exactly zero variance: a constant shifted to where floats are exact
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the reference: scipy warns for any constant sample
        exact = sps.ttest_ind(np.array(CONSTANT) - 3.2 + 4.0, np.array(VARIED) - 3.2 + 4.0, equal_var=equal_var)
    assert res["t"] == pytest.approx(exact.statistic) and res["p"] == pytest.approx(exact.pvalue)


def test_an_anova_with_one_constant_group_is_computed_without_the_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = one_way_anova({"0.6": CONSTANT, "1.0": VARIED, "0.8": [2.0, 2.5, 2.2]})
    assert res["status"] == "ok" and res["p"] is not None


def test_other_warnings_are_not_silenced():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ttest(CONSTANT, VARIED)
        warnings.warn("something else", RuntimeWarning, stacklevel=1)
    assert [str(w.message) for w in caught] == ["something else"]
