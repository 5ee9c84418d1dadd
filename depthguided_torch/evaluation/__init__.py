"""The evaluation harness (the laboratory, not the product): labelled datasets, synthetic scenes,
the peers, metrics, the harness that runs them, and the demo.

It may import the library; the library never imports it.
"""
