"""Readers that turn a dataset on disk into a list of :class:`~data_modules.records.CaseRecord`."""
