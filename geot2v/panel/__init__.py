"""Panels: manifests of clips, resumable local / Ray execution, compilation into one table."""
