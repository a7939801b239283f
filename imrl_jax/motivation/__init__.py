"""motivation"""
