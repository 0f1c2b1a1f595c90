"""monoslam.tools"""
