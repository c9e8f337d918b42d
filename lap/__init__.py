"""lap: language-action pre-training for vision-language-action models (docs/architecture.md maps the packages)."""
