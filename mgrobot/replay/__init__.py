"""Looking at recordings: Rerun logging of datasets and trials, replays rendered to PNG."""
