"""The `robocopilot` command: a thin composition root over control/, server/ and learning/."""
