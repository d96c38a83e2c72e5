"""Reports: load results from the store into DataFrames, then render tables or figures."""
