"""aortaiga.geometry"""
