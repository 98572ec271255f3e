"""Benchmarks (``spiderbot-rt bench ...``): figures for the issues' speed and memory targets."""
