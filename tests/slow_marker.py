"""The rule of the ``slow`` marker that a test can check: a test that requests a trained-model fixture, directly
or through another fixture, carries the marker, so that ``pytest -m "not slow"`` never trains a model.
``conftest.py`` applies it before each test's setup (the model is not trained for a test that breaks it)."""

# Fixtures that train a model: conftest.py's, and the module fixtures of test_system, test_ensemble, test_joint,
# test_neural (all named ``trained``) and test_robust_stats.
TRAINED_MODEL_FIXTURES = frozenset({"hmm_model", "neural_model", "stem_model", "trained", "dropout_system"})


def unmarked_model_fixtures(item) -> list[str]:
    """The trained-model fixtures ``item`` requests although it is not marked slow (empty when it keeps the rule)."""
    if item.get_closest_marker("slow") is not None:
        return []
    return sorted(TRAINED_MODEL_FIXTURES.intersection(getattr(item, "fixturenames", ())))


def message(item, names) -> str:
    return (f"{item.nodeid} requests the trained-model fixture {', '.join(names)} but is not marked slow: "
            "add @pytest.mark.slow (or pytestmark = pytest.mark.slow for the module)")
