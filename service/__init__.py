"""monoslam.service"""
