import hashlib

from carlalite_env.digest import CHUNK_BYTES, file_sha256


def test_file_sha256_is_the_sha256_of_the_bytes_across_chunks(tmp_path):
    data = bytes(range(256)) * (CHUNK_BYTES // 256 * 2 + 3)  # over two chunks, the last one partial
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    assert file_sha256(path) == hashlib.sha256(data).hexdigest()
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert file_sha256(str(empty)) == hashlib.sha256(b"").hexdigest()
