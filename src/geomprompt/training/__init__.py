"""Training: the shared loop, the paper recipe, schedules, losses."""
