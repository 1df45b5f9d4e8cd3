"""The search registry (``search/registry.py``)."""

import torch

from torch_pepper import names

torch.set_num_threads(1)


def test_algorithm_names_are_the_search_registry():
    from torch_pepper.search import REGISTRY

    assert tuple(REGISTRY) == names.ALGORITHMS
