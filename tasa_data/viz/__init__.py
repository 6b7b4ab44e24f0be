"""Rerun logging of episodes, live and from a dataset; fed data, pulls from nothing."""
