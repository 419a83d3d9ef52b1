"""The lazy backend registry: names resolve to classes, weights go where a constructor takes
them."""

import pytest

from geot2v.errors import SpecError
from geot2v.flow import get_flow_backend
from geot2v.registry import build


class _Weighted:
    def __init__(self, weights_dir=None, k=1):
        self.weights_dir, self.k = weights_dir, k


class _Plain:
    def __init__(self, k=1):
        self.k = k


TABLE = {"weighted": f"{__name__}:_Weighted", "plain": f"{__name__}:_Plain"}


def test_weights_go_only_to_a_backend_that_loads_them(tmp_path):
    assert build("thing", TABLE, "weighted", tmp_path, k=2).weights_dir == tmp_path
    # no weights_dir argument: none passed
    assert build("thing", TABLE, "plain", tmp_path, k=2).k == 2
    assert build("thing", TABLE, "weighted", None).weights_dir is None
    # a classical flow takes no weights
    assert get_flow_backend("farneback", tmp_path).name == "farneback"


def test_an_unknown_name_is_a_typed_error_with_the_near_names():
    with pytest.raises(SpecError, match="did you mean weighted"):
        build("thing", TABLE, "weightd")
