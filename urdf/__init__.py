"""Model files of the station (Drake package `ffc_twin_models`, see package.xml)."""
