"""The evaluation report and the sweep's results, one role per module: the SPEC §9
protocol and the paper's claims (protocol), the training curves from the logs (curves),
the figures (figures), the behaviour animations (animations), the report's index.html
(index), and a sweep's summary, tables and page (sweep). The command lines that run them
are aec_dist.evaluate and aec_dist.sweep.
"""
