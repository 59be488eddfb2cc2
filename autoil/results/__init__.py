"""What a run's or a grid's numbers are: the run report (``report``, with the strategies'
sections in ``report_strategies``) and the statistics behind every comparison (``stats``)."""
