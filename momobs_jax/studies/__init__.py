"""Studies: the config, the chunked, resumable runner and its labelled results; the step-
response study; bundled study configs and tuned gains.
"""
