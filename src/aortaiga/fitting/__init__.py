"""aortaiga.fitting"""
