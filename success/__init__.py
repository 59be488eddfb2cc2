"""Success detection: tags every committed episode (env ground truth, pixel rule, learned
classifier, human label), audits detector error and watches success-rate stationarity.

Not yet implemented: issue 6 delivers it.
"""
