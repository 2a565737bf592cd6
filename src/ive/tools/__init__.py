"""ive.tools"""
