using System;
using System.Globalization;
using System.IO;
using System.Text;
using Newtonsoft.Json;
using Newtonsoft.Json.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Parses one JSON document the way Python's json module reads the wire: strict UTF-8,
    /// double-quoted strings and names, no comments, nothing after the document. Newtonsoft
    /// alone is lenient (single quotes, bare names, comments, ISO strings turned into dates);
    /// a frame the server would reject must not be accepted here, so tokens are checked one by one.
    /// </summary>
    public static class StrictJson
    {
        private static readonly UTF8Encoding Utf8 = new UTF8Encoding(false, true);

        /// <summary>Parse UTF-8 bytes; throws ProtocolException(malformed) saying what is wrong.</summary>
        public static JToken Parse(byte[] data)
        {
            string text;
            try
            {
                text = Utf8.GetString(data);
            }
            catch (ArgumentException exc)
            {
                throw new ProtocolException(RejectReasons.Malformed, "not UTF-8: " + exc.Message);
            }
            return Parse(text);
        }

        public static JToken Parse(string text)
        {
            var reader = new JsonTextReader(new StringReader(text))
            {
                DateParseHandling = DateParseHandling.None,
                FloatParseHandling = FloatParseHandling.Double,
            };
            try
            {
                if (!reader.Read())
                    throw Bad("empty document");
                JToken root = ReadValue(reader);
                if (reader.Read())
                    throw Bad("unexpected " + reader.TokenType + " after the document");
                return root;
            }
            catch (JsonException exc)
            {
                throw Bad(exc.Message);
            }
        }

        private static ProtocolException Bad(string what)
        {
            return new ProtocolException(RejectReasons.Malformed, "not JSON: " + what);
        }

        private static JToken ReadValue(JsonTextReader reader)
        {
            switch (reader.TokenType)
            {
                case JsonToken.StartObject:
                    var obj = new JObject();
                    while (true)
                    {
                        if (!reader.Read())
                            throw Bad("unterminated object");
                        if (reader.TokenType == JsonToken.EndObject)
                            return obj;
                        if (reader.TokenType != JsonToken.PropertyName)
                            throw Bad("expected a property name, got " + reader.TokenType);
                        if (reader.QuoteChar != '"')
                            throw Bad("property names must be double-quoted (at " + reader.Path + ")");
                        string name = (string)reader.Value;
                        if (!reader.Read())
                            throw Bad("unterminated object");
                        obj[name] = ReadValue(reader); // a repeated name keeps the last value, as in Python
                    }
                case JsonToken.StartArray:
                    var arr = new JArray();
                    while (true)
                    {
                        if (!reader.Read())
                            throw Bad("unterminated array");
                        if (reader.TokenType == JsonToken.EndArray)
                            return arr;
                        arr.Add(ReadValue(reader));
                    }
                case JsonToken.String:
                    if (reader.QuoteChar != '"')
                        throw Bad("strings must be double-quoted (at " + reader.Path + ")");
                    return new JValue((string)reader.Value);
                case JsonToken.Integer:
                    if (!(reader.Value is long))
                        throw Bad("integer outside the 64-bit range (at " + reader.Path + ")");
                    return new JValue((long)reader.Value);
                case JsonToken.Float:
                    double d = Convert.ToDouble(reader.Value, CultureInfo.InvariantCulture);
                    if (double.IsNaN(d) || double.IsInfinity(d))
                        throw Bad("NaN and Infinity are not JSON (at " + reader.Path + ")");
                    return new JValue(d);
                case JsonToken.Boolean:
                    return new JValue((bool)reader.Value);
                case JsonToken.Null:
                    return JValue.CreateNull();
                default:
                    throw Bad("unsupported token " + reader.TokenType + " (at " + reader.Path + ")");
            }
        }
    }
}
