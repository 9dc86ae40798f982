"""Reading HDF5 files that must be self-contained (recordings, datasets).

HDF5 can make a file read others: an external link (``ExternalLink``) names an object in another
file, a soft link names a path that may resolve to one, a dataset's raw data may live in external
files, and a virtual dataset maps other files' datasets. echomark's files are written with none of
these, so a file that has any is refused before anything in it is read: opening it would read
whatever file the link names (any file the user can read, from a file handed over by anyone).
"""

from __future__ import annotations

from ..errors import InputError

#: more links than this and the file is not one of echomark's (a recording has about a dozen)
MAX_LINKS = 100_000


def check_self_contained(f, source: str, *, fix: str) -> None:
    """Refuse an open HDF5 file with any link other than a hard link, or a dataset whose data is
    stored outside it (external storage, virtual dataset).

    The walk reads the links themselves, follows hard links only and visits every group once, so
    it neither leaves the file nor loops; every link and dataset met is checked.

    Parameters
    ----------
    f : h5py.File
        The file, open for reading.
    source : str
        Named in the error (the file's path).
    fix : str
        The error's fix (how to get a self-contained file).

    Raises
    ------
    InputError
        Naming the first object that is a soft or external link, or a dataset stored outside the file.
    """
    import h5py

    found = []
    seen = {f["/"].id}  # groups by object identity: a group hard-linked twice (or into itself) is walked once
    stack = [(f, "")]
    count = 0
    while stack and not found:
        group, prefix = stack.pop()
        for key in group:  # the link names: listing them resolves nothing
            count += 1
            name = prefix + key
            if count > MAX_LINKS:
                found.append((None, f"more than {MAX_LINKS} objects: not an echomark file"))
                break
            link = group.get(key, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                found.append((name, f"is an external link to {link.filename!r}:{link.path!r}"))
            elif isinstance(link, h5py.SoftLink):
                found.append((name, f"is a soft link to {link.path!r}"))
            elif not isinstance(link, h5py.HardLink):
                found.append((name, f"is a link of unknown kind ({type(link).__name__})"))
            else:
                obj = group.get(key)  # a hard link: stays in the file
                if isinstance(obj, h5py.Dataset) and (obj.external or obj.is_virtual):
                    found.append((name, "is stored outside the file (external or virtual storage)"))
                elif isinstance(obj, h5py.Group) and obj.id not in seen:
                    seen.add(obj.id)
                    stack.append((obj, name + "/"))
            if found:
                break
    if found:
        name, why = found[0]
        what = f"{name!r} {why}" if name is not None else why
        raise InputError(f"{what}: echomark reads self-contained files only", fix, source)
