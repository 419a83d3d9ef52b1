"""Reports: tables and figures are pure views of the compiled panel table (compile, then render)."""
