"""Building blocks of :mod:`kinesync.simulate`: camera models, analytic motion and marker rendering."""
