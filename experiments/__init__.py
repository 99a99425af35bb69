"""The science of the project: the paper grid (its runs and report), the toy demo, the critic studies. Their
reports are written under runs/ unless --docs asks for the committed pages; speed lives in benchmarks/."""
