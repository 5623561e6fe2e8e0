"""Which link, and where: collision isolation and contact-point localisation from the
estimated external torques (:mod:`.candidates`, :mod:`.localize`)."""
