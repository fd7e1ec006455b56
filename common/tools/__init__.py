"""Offline tools: the in-process engine, reprocess/diff/info of recordings, and the dataset importers."""
