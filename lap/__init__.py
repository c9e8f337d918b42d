"""lap: language-action pre-training for vision-language-action models (docs/architecture.md maps the packages)."""

PROJECT_NAME = "lap"
"""The project's name where it is not the method's: experiment prefixes, the server's name, a reader's
metadata key. A test (tests/unit/test_methods_registry.py) keeps method names out of the code outside lap/methods."""
