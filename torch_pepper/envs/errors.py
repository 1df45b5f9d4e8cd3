"""The error of an env that cannot be trained on as it was given."""

from __future__ import annotations

__all__ = ["EnvSetupError"]


class EnvSetupError(ValueError):
    """The env cannot be trained on as it was given (an id Gymnasium does not know, discrete
    actions, no time limit, ...): raised while the envs are built, before a run writes anything.

    Attributes:
        problem: what is wrong.
        keyword, value: the ``train`` argument that fixes it and a value to give it (the
            message then ends "pass keyword=value"), or None and "": the message is the problem.
    """

    def __init__(self, problem: str, keyword: str | None = None, value: str = "") -> None:
        self.problem, self.keyword, self.value = problem, keyword, value
        super().__init__(problem if keyword is None else f"{problem}: pass {keyword}={value}")
