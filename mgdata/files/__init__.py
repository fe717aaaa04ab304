"""Writing and reading files safely: atomic writes (:mod:`~mgdata.files.atomic`), one output policy
checked before any work (:mod:`~mgdata.files.outputs`), one writer per collection folder
(:mod:`~mgdata.files.lock`), object storage through fsspec (:mod:`~mgdata.files.remote`) and zip
archives checked member by member (:mod:`~mgdata.files.archive`). Import the module you need; this
package loads none of them."""

__all__: list[str] = []
