"""Pretraining: the fit loop (:mod:`.fit`, names no study), checkpoints (:mod:`.checkpoint`), each
method's loss wiring over batches (:mod:`.losses`) and ICRG's three stages (:mod:`.icrg`)."""
