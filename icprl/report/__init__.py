"""Results: typed records (:mod:`.records`), summaries over tasks x seeds, tables, figures, reports."""
