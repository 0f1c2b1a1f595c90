"""monoslam.backends"""
