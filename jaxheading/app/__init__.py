"""The top floor: the `jaxheading` command line. It may import every layer; nothing imports it."""
