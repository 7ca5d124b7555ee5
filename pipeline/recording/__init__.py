"""Recording: episodes written as trials run, read back and replayed (:mod:`.episode`)."""
