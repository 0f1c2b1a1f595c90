"""monoslam.tools.commands"""
