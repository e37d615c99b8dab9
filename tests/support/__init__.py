"""Helpers the tests share (no tests here): a scripted emulator, the CLI as a child, EDS files."""
