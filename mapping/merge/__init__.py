"""Merging labelled maps from several robots (ground and aerial) into one shared map."""
