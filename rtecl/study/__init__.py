"""The studies of ``rtecl reproduce``: what each runs (``runs``), the resumable campaign that runs
them (``campaign``), one module per study with its tables and plots (``design``, ``units``,
``formats``), the design's published figures and claims (``published``, ``claims``)."""
