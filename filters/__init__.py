"""monoslam.filters"""
