"""Tests of the capture node: sources, takes, publishing, the CLI."""
