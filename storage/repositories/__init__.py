"""Repository functions: the only way anything touches the database. Each takes a Session."""
