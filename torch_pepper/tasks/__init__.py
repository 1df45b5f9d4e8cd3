"""The thesis's experiments as runnable tasks (``torch-pepper arm|nao|bukin``)."""
