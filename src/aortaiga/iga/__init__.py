"""aortaiga.iga"""
