"""Imitation learning (thesis Part II): experts that see downstream traffic, and the learners
that imitate them from local observations (behaviour cloning and DAgger, ``dagger``)."""
