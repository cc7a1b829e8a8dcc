"""
Reading a contract mapping key by key, so that every error names the file and the key path.

A Section wraps one mapping (the top level, `alignment`, `observation[2]`, ...): typed reads
say what was expected and what was found, and `finish` rejects keys nothing read (typos).
"""


class ContractError(ValueError):
    """An invalid contract; the message names the file and the offending key."""


_KIND_NAMES = {str: 'a string', int: 'a number', float: 'a number', bool: 'true or false',
               list: 'a list'}


class Section:
    """A mapping being validated: typed reads that name the key path, then unknown-key check."""

    def __init__(self, value, where, source):
        self.where, self.source = where, source
        if not isinstance(value, dict):
            self.fail(f'must be a mapping, got {type(value).__name__}')
        self.value, self.used = value, set()

    def fail(self, text, key=None):
        path = f'{self.where}.{key}' if key and self.where else (key or self.where or 'top level')
        raise ContractError(f'contract {self.source}: {path}: {text}')

    def get(self, key, kinds, default=..., check=None, hint=''):
        self.used.add(key)
        if key not in self.value:
            if default is ...:
                self.fail(f'is required{hint}', key)
            return default
        value = self.value[key]
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            names = [_KIND_NAMES[k] for k in kinds if k in _KIND_NAMES]
            self.fail(f'must be {" or ".join(dict.fromkeys(names))}, got {value!r}', key)
        if check and not check(value):
            self.fail(f'invalid value {value!r}{hint}', key)
        return value

    def choice(self, key, options, default=...):
        value = self.get(key, (str,), default)
        if value not in options:
            self.fail(f'must be one of {", ".join(options)}, got {value!r}', key)
        return value

    def strings(self, key, default=...):
        if key not in self.value and default is not ...:
            self.used.add(key)
            return default
        value = self.get(key, (list, str))  # a missing required key fails here
        items = [value] if isinstance(value, str) else value
        if not items:
            self.fail('must not be empty', key)
        if not all(isinstance(x, str) and x for x in items):
            self.fail(f'must be a list of non-empty strings, got {value!r}', key)
        return tuple(items)

    def numbers(self, key, default=...):
        self.used.add(key)
        if key not in self.value:
            if default is ...:
                self.fail('is required', key)
            return default
        value = self.value[key]
        items = list(value) if isinstance(value, list) else [value]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in items):
            self.fail(f'must be a number or a list of numbers, got {value!r}', key)
        return tuple(float(x) for x in items)

    def finish(self):
        unknown = sorted(set(self.value) - self.used, key=str)
        if unknown:
            self.fail(f'unknown key {unknown[0]!r} (known keys: {", ".join(sorted(self.used))})')
